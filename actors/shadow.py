"""Stage C, shadow: the approved baseline acts while the candidate only proposes.

Each step's record holds the candidate's proposal, what Π_C would have made of it, and
the baseline action actually sent, beside reward, evaluator, deadline and authority —
one timeline, one MCAP file per episode (DIR/shadow/). Then the candidate itself faces
four injected faults, through a signed zenoh bus and the actor's own slot, gate and Π_C
(`hil.actors.shadow_tests`): its proposals delayed past the deadline, its checkpoints
arriving out of order, a takeover mid-episode, and a mid-episode rollback to the
approved baseline. Their results go to DIR/shadow/tests.json.
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from hil.actors.build import make_components
from hil.actors.compose import compose, policy_obs
from hil.actors.evaluate import config_for_policy
from hil.actors.hooks import ActorHook, StepDone, StepStart
from hil.actors.loop import ActorLoop, NextFeatures
from hil.actors.recording import Recorder
from hil.actors.shadow_tests import run_fault_tests
from hil.cell.protocol import safety_cell_of
from hil.config import HilConfig
from hil.policy import PolicyNet, load_policy, one_torch_thread
from hil.safety import SafetyLayer
from hil.seeds import seed_range
from hil.vision import proprio

__all__ = ["run_shadow", "ShadowProposer"]


class ShadowProposer(ActorHook):
    """Before each step: the candidate's proposal and its projection; after it, they replace
    the baseline's proposal in the record, while the sent action stays the baseline's."""

    RANK = {"before": 45, "after": 35}  # after authority is settled; before the recorder

    def __init__(self, cfg: HilConfig, policy: PolicyNet | None, cell, vision=None) -> None:
        self.cfg, self.policy, self.cell = cfg, policy, cell
        self.vision = vision  # hil.vision.ImageFeatures of a vision block: the candidate sees view 0
        self.safety = SafetyLayer(cfg.cell.safety)  # the candidate's own Π_C: its history is its own
        self.pending: tuple | None = None

    def before(self, step: StepStart) -> StepStart:
        horizon = self.cfg.cell.max_episode_steps if self.cfg.actor.episode_clock else 0
        residual, clock = self.cfg.actor.mode == "residual", step.t / horizon if horizon else None
        if self.vision is None:
            pobs = policy_obs(step.state, step.base, residual, clock)
        else:
            pobs = np.concatenate([policy_obs(proprio(step.state), step.base, residual, clock),
                                   self.vision.views(step.frames)[:self.vision.view_dim]])
        delta = (self.policy.act(pobs, deterministic=True) if self.policy is not None
                 else np.zeros(4, np.float32))
        proposal = compose(self.cfg.actor.mode, step.base, delta, self.cfg.actor.residual_alpha)
        # Its age as the actor measures its own: from the observation, less the hooks' pauses.
        age = max(0.0, time.monotonic() - step.observed_at - step.paused_s)
        projection = self.safety.project(proposal, self.cell.safety_context(), age_s=age)
        self.pending = (delta, proposal, projection)
        return step

    def after(self, step: StepDone) -> StepDone:
        delta, proposal, projection = self.pending
        return replace(step, policy_action=delta, proposal=proposal, projection=projection,
                       sent=step.projection.sent)

    def reset(self) -> None:
        """Between episodes, as the actor's own Π_C: a latched stop ends with its episode."""
        self.safety.reset()
        self.safety.clear_stop()


def run_shadow(cfg: HilConfig, baseline_file: str, candidate_file: str, slice_name: str, episodes: int,
               out_dir: Path, seed0: int = seed_range("shadow").start, progress=None) -> dict:
    """Shadow episodes, then the four fault tests on the candidate; returns (and writes) the tests'
    results. The rollback checkpoint is the approved baseline (`baseline_file`; "" = the nominal
    skill, which a residual candidate expresses as δa = 0)."""
    out_dir = Path(out_dir)
    base_cfg = config_for_policy(cfg, baseline_file)
    cand_cfg = config_for_policy(cfg, candidate_file)
    env, safety, base, slot = make_components(base_cfg, slice_name, baseline_file)
    policy = load_policy(Path(candidate_file))[0] if candidate_file else None
    from hil.vision import image_features_of

    proposer = ShadowProposer(cand_cfg, policy, safety_cell_of(env), image_features_of(cand_cfg))
    loop = ActorLoop("shadow", env, base_cfg.actor, safety, base, slot, deterministic=True, seed=seed0)
    loop.attach([NextFeatures(loop), proposer, Recorder("shadow", out_dir, loop.events)])
    try:
        with one_torch_thread():
            for i in range(episodes):
                proposer.reset()
                loop.run_episode(i + 1, seed0 + i)
                if progress is not None:
                    progress(i + 1)
    finally:
        env.close()
    tests = run_fault_tests(cfg, baseline_file, candidate_file, slice_name, out_dir / "faults", seed0)
    (out_dir / "tests.json").write_text(json.dumps(tests, indent=2))
    return tests
