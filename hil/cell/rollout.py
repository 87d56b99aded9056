"""One visible episode loop for the nominal skill: observe → skill → Π_C → step.

Used by `hil cell check`, the benchmark and the tests; the actor issue builds the
full loop (records, transport, operator) on the same order of operations.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from hil.cell.skill import NominalSkill
from hil.safety import SafetyLayer
from hil.stats import SuccessRow, wilson_interval

__all__ = ["EpisodeSummary", "run_skill_episode", "run_slice"]


@dataclass(frozen=True)
class EpisodeSummary:
    seed: int
    success: bool
    reason: str
    steps: int
    max_force_n: float
    protective_stop: bool
    projections_changed: int  # steps where Π_C changed the proposal


def run_skill_episode(env: gym.Env, skill: NominalSkill, safety: SafetyLayer, seed: int) -> EpisodeSummary:
    cell = env.unwrapped
    obs, _ = env.reset(seed=seed)
    skill.reset()
    safety.reset()
    safety.clear_stop()
    max_force, changed, steps = 0.0, 0, 0
    while True:
        proposal = skill.act(obs["state"])
        projection = safety.project(proposal, cell.safety_context())
        if projection.flags.protective_stop:
            cell.protective_stop(safety.stop_reason)
        changed += projection.changed
        obs, _, terminated, truncated, info = env.step(projection.sent.astype(np.float32))
        steps += 1
        record = info["record"]
        max_force = max(max_force, record.force_n)
        if terminated or truncated:
            break
    v = record.verdict
    return EpisodeSummary(seed, v.success, v.reason, steps, max_force, record.protective_stop, changed)


def run_slice(env: gym.Env, skill: NominalSkill, safety: SafetyLayer, seeds: range, progress=None) -> SuccessRow:
    """Run the skill on every seed and tabulate the evaluator's verdicts."""
    reasons: dict[str, int] = {}
    successes, steps = 0, 0
    for i, seed in enumerate(seeds):
        ep = run_skill_episode(env, skill, safety, seed)
        successes += ep.success
        steps += ep.steps
        reasons[ep.reason] = reasons.get(ep.reason, 0) + 1
        if progress is not None:
            progress(i + 1, len(seeds), successes)
    cfg = env.unwrapped.cfg
    return SuccessRow(cfg.slice, f"nominal skill ({cfg.sampling} sampling)", len(seeds), successes,
                      wilson_interval(successes, len(seeds)), steps / max(1, len(seeds)), reasons)
