"""Stage C, shadow: the approved baseline acts while the candidate only proposes.

Each step's record holds the candidate's proposal, what Π_C would have made of it, and
the baseline action actually sent, beside reward, evaluator, deadline and authority —
one timeline, one MCAP file per episode (DIR/shadow/). Then four deterministic tests,
written to DIR/shadow/tests.json:

    stale     a candidate proposal stamped past Π_C's deadline is rejected (held)
    reorder   checkpoints arriving newest-first: the older one is refused
    handoff   takeover → action → handback on the authority gate gives the timeline in order
              (hold until the first command, the operator's action, then the policy)
    rollback  swapping the rollback checkpoint in mid-episode makes the candidate's
              proposals the baseline's, exactly, from the next step on
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from hil.actors.authority import AuthorityGate
from hil.actors.build import make_components
from hil.actors.compose import compose, policy_obs
from hil.actors.evaluate import config_for_policy
from hil.actors.hooks import ActorHook, StepDone, StepStart
from hil.actors.loop import ActorLoop, NextFeatures
from hil.actors.recording import Recorder
from hil.actors.slot import PolicySlot
from hil.cell.protocol import safety_cell_of
from hil.config import HilConfig
from hil.messages import CheckpointMessage, OperatorMessage
from hil.policy import PolicyNet, load_policy
from hil.safety import SafetyLayer
from hil.seeds import seed_range

__all__ = ["run_shadow", "ShadowProposer"]


class ShadowProposer(ActorHook):
    """Before each step: the candidate's proposal and its projection; after it, they replace
    the baseline's proposal in the record, while the sent action stays the baseline's."""

    RANK = {"before": 45, "after": 35}  # after authority is settled; before the recorder

    def __init__(self, cfg: HilConfig, policy: PolicyNet | None, cell,
                 rollback: tuple[HilConfig, PolicyNet | None] | None = None) -> None:
        self.cfg, self.policy, self.cell = cfg, policy, cell
        self.candidate = (cfg, policy)
        self.rollback = rollback or (cfg, None)  # (its config, its policy): None = residual zero
        self.safety = SafetyLayer(cfg.cell.safety)  # the candidate's own Π_C: its history is its own
        self.pending: tuple | None = None
        self.rollback_at: int | None = None  # (episode step) at which the rollback checkpoint is swapped in
        self.after_rollback: list[bool] = []  # per step after the swap: proposal == the baseline's

    def before(self, step: StepStart) -> StepStart:
        if self.rollback_at is not None and step.t == self.rollback_at:
            self.cfg, self.policy = self.rollback  # the rollback checkpoint, in its own action space
        horizon = self.cfg.cell.max_episode_steps if self.cfg.actor.episode_clock else 0
        pobs = policy_obs(step.state, step.base, self.cfg.actor.mode == "residual",
                          step.t / horizon if horizon else None)
        delta = (self.policy.act(pobs, deterministic=True) if self.policy is not None
                 else np.zeros(4, np.float32))
        proposal = compose(self.cfg.actor.mode, step.base, delta, self.cfg.actor.residual_alpha)
        projection = self.safety.project(proposal, self.cell.safety_context(), stamp=time.monotonic())
        rolled_back = self.rollback_at is not None and step.t >= self.rollback_at
        self.pending = (delta, proposal, projection, rolled_back)
        return step

    def after(self, step: StepDone) -> StepDone:
        delta, proposal, projection, rolled_back = self.pending
        if rolled_back:
            self.after_rollback.append(bool(np.array_equal(proposal, step.proposal)))
        return replace(step, policy_action=delta, proposal=proposal, projection=projection,
                       sent=step.projection.sent)

    def reset(self) -> None:
        """Between episodes, as the actor's own Π_C: a latched stop ends with its episode."""
        self.safety.reset()
        self.safety.clear_stop()
        self.cfg, self.policy = self.candidate


def run_shadow(cfg: HilConfig, baseline_file: str, candidate_file: str, slice_name: str, episodes: int,
               out_dir: Path, seed0: int = seed_range("shadow").start) -> dict:
    """Shadow episodes and the four tests; returns (and writes) the tests' results. The rollback
    checkpoint is the approved baseline (`baseline_file`; "" = the nominal skill, residual zero)."""
    out_dir = Path(out_dir)
    base_cfg = config_for_policy(cfg, baseline_file)
    cand_cfg = config_for_policy(cfg, candidate_file)
    env, safety, base, slot = make_components(base_cfg, slice_name, baseline_file)
    policy = load_policy(Path(candidate_file))[0] if candidate_file else None
    rollback = (base_cfg, load_policy(Path(baseline_file))[0] if baseline_file else None)
    proposer = ShadowProposer(cand_cfg, policy, safety_cell_of(env), rollback)
    loop = ActorLoop("shadow", env, base_cfg.actor, safety, base, slot, deterministic=True, seed=seed0)
    loop.attach([NextFeatures(loop), proposer, Recorder("shadow", out_dir, loop.events)])
    try:
        for i in range(episodes):
            proposer.reset()
            proposer.rollback_at = 5 if i == episodes - 1 else None  # the last episode tests the rollback
            loop.run_episode(i + 1, seed0 + i)
    finally:
        env.close()
    tests = {"stale": _stale_test(cand_cfg), "reorder": _reorder_test(cand_cfg, policy),
             "handoff": _handoff_test(cfg), "rollback": {
                 "pass": bool(proposer.after_rollback) and all(proposer.after_rollback),
                 "detail": f"{sum(proposer.after_rollback)} of {len(proposer.after_rollback)} proposals after the "
                           "mid-episode swap equal the baseline's"}}
    (out_dir / "tests.json").write_text(json.dumps(tests, indent=2))
    return tests


def _stale_test(cfg: HilConfig) -> dict:
    clock = [100.0]
    layer = SafetyLayer(cfg.cell.safety, clock=lambda: clock[0])
    p = layer.project(np.full(4, 0.5, np.float32), None, stamp=clock[0] - 2 * cfg.cell.safety.deadline_s)
    ok = p.flags.rejected_stale and not np.any(p.sent)
    return {"pass": bool(ok), "detail": f"a proposal {2 * cfg.cell.safety.deadline_s * 1000:.0f} ms old: "
                                        + ("rejected and held" if ok else "NOT rejected")}


def _reorder_test(cfg: HilConfig, policy: PolicyNet | None) -> dict:
    net = policy or PolicyNet(29, 4)
    slot = PolicySlot(net.obs_dim, net.act_dim, cfg.transport.max_message_bytes)
    for version in (2, 1):  # the newer first, the older after it
        slot.inbox.put(("shadow", CheckpointMessage(version, net.architecture(), net.weights()).to_bytes()))
    swapped = slot.swap_if_newer()
    ok = swapped and slot.version == 2 and slot.stale == 1
    return {"pass": bool(ok), "detail": f"v2 then v1 arrived: holds v{slot.version}, refused {slot.stale} older"}


def _handoff_test(cfg: HilConfig) -> dict:
    clock = [1000.0]
    gate = AuthorityGate("shadow", cfg.operator, clock=lambda: clock[0])
    script = [("takeover", None), ("action", (0.1, 0.0, 0.0, 0.0)), ("handback", None)]
    holders = []
    for seq, (kind, action) in enumerate(script, start=1):
        gate.inbox.put(("shadow", OperatorMessage("op", seq, clock[0], "supervisor", kind, -1, action).to_bytes()))
        gate.poll()
        holders.append(gate.command()[0])
    kinds = [e.kind for e in gate.drain_records() if hasattr(e, "kind")]
    want = ["intervention_request", "controller_acceptance", "policy_queue_purge", "human_recovery",
            "handback_request", "handback_approval"]
    # Between the takeover and the operator's first command the cell holds still (nobody's action).
    ok = holders == ["hold", "operator", "policy"] and kinds == want
    return {"pass": ok, "detail": f"authority {holders}; timeline {kinds}"}
