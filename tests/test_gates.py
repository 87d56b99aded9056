"""Gates that can fail: each is made to fail once on real records (real MuJoCo, real MCAP)."""

import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from hil.actors.build import make_components
from hil.actors.evaluate import recording_loop
from hil.budgets.deadlines import deadline_gate
from hil.config import load_config
from hil.records import STEP_TOPIC, read_topics


class _SlowPolicy:
    """A residual policy that thinks for `delay_s` before each zero δa (a slowed policy)."""

    def __init__(self, delay_s: float, act_dim: int = 4) -> None:
        self.delay_s, self.act_dim = delay_s, act_dim

    def act(self, pobs, deterministic=True, generator=None):
        time.sleep(self.delay_s)
        return np.zeros(self.act_dim, np.float32)


def _residual_episode(out: Path, delay_s: float, steps: int = 12) -> None:
    cfg = load_config(None, ["actor.mode=residual"])
    env, safety, base, slot = make_components(cfg, "tight-offset")
    slot.policy = _SlowPolicy(delay_s)
    loop = recording_loop("a0", env, cfg, safety, base, slot, out, seed=50_000)
    try:
        loop.run_episode(1, 50_000, max_steps=steps)
    finally:
        env.close()


def test_the_deadline_gate_measures_from_the_observation_and_fails_under_a_slowed_policy(tmp_path):
    _residual_episode(tmp_path / "fast" / "eval" / "candidate", 0.0)
    _residual_episode(tmp_path / "slow" / "eval" / "candidate", 0.08)
    fast = deadline_gate(tmp_path / "fast", 0.05, 0, 0.001)
    slow = deadline_gate(tmp_path / "slow", 0.05, 0, 0.001)
    assert fast["pass"] is True and fast["evaluation"]["age_max_ms"] < 50
    assert slow["pass"] is False and slow["evaluation"]["misses"] == slow["evaluation"]["steps"] == 12
    assert slow["evaluation"]["age_p50_ms"] >= 80 and "12 of 12 actions older than 50 ms" in slow["detail"]
    # Π_C measured the same age and held every late action: nothing was sent.
    steps = read_topics(next((tmp_path / "slow" / "eval" / "candidate").glob("*.mcap")))[STEP_TOPIC]
    assert all("rejected_stale" in s["projection_flags"] and not any(s["sent"]) for s in steps)
    assert all(s["action_age_s"] >= 0.08 and 0 <= s["queue_delay_s"] < 0.01 for s in steps)


class _DiagonalPress:
    """A residual that games the pose-progress term: it pushes sideways while the skill presses,
    so the peg jams at the hole mouth (close to it, never in it)."""

    def act(self, pobs, deterministic=True, generator=None):
        return np.array([1.0, 1.0, 0.0, 0.0], np.float32)


def _training_records(run: Path, sets: list[str]) -> object:
    """Six plain nominal-skill episodes and six with the diagonal press, as actor a0's training files."""
    cfg = load_config(None, ["actor.mode=residual", *sets])
    env, safety, base, slot = make_components(cfg, "nominal")
    loop = recording_loop("a0", env, cfg, safety, base, slot, run / "actors" / "a0" / "episodes", seed=60_000)
    try:
        for i in range(12):
            slot.policy = _DiagonalPress() if i % 2 else None
            loop.run_episode(i + 1, 60_000 + i)
    finally:
        env.close()
    return cfg


def test_stage_a_catches_a_policy_that_games_one_reward_term(tmp_path):
    from hil.budgets.card import Thresholds
    from hil.budgets.evidence import replay_stage

    honest = _training_records(tmp_path / "honest", [])
    gamed = _training_records(tmp_path / "gamed", ["cell.reward.pose_progress=1000.0", "cell.reward.success=0.01",
                                                   "cell.reward.depth_progress=0.0"])
    ok = replay_stage(tmp_path / "honest", honest.cell.reward, Thresholds())["disagreement"]
    bad = replay_stage(tmp_path / "gamed", gamed.cell.reward, Thresholds())["disagreement"]
    assert ok["pass"] is True and ok["misranking"] < 0.25
    assert bad["pass"] is False and bad["misranking"] > 0.4
    assert "rank a failed episode at or above a successful one" in bad["detail"] and "most in phase" in bad["detail"]
