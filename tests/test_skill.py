"""The nominal skill solves the nominal bin, fails measurably more on the failure slice, and its
spiral search finds holes the calibration error hid beyond the chamfer."""

from dataclasses import replace

import gymnasium as gym
import numpy as np

from hil.cell import ENV_ID, NominalSkill
from hil.cell.check import binomial_gap_ok
from hil.cell.rollout import run_skill_episode, run_slice
from hil.config import CellConfig
from hil.safety import SafetyLayer


def _row(slice_name: str, n: int):
    cfg = CellConfig(slice=slice_name)
    env = gym.make(ENV_ID, config=cfg)
    try:
        result = run_slice(env, NominalSkill(cfg.action, cfg.skill), SafetyLayer(cfg.safety), range(500, 500 + n))
    finally:
        env.close()
    assert sum(result.reasons.values()) == n
    return result


def test_nominal_bin_nearly_always_and_failure_slice_measurably_less():
    nominal = _row("nominal", 40)
    failure = _row("tight-offset", 80)
    assert nominal.rate >= 0.9
    assert binomial_gap_ok(nominal, failure), (nominal.ci95, failure.ci95)  # 95 % intervals apart


class _PhaseLog(NominalSkill):
    """The skill, logging its phase name after every step it acts on."""

    def reset(self) -> None:
        super().reset()
        self.phases: list[str] = []

    def act(self, state):
        action = super().act(state)
        self.phases.append(self.phase_name)
        return action


def _search_episode(cfg: CellConfig, seed: int) -> tuple[bool, list[str], float]:
    """(success, phase names per step, calibration error in m) of one episode, through the
    same loop as `hil cell check`. The error is its larger axis: the hole and its chamfer are
    square, so a diagonal error of 1.8 mm can still land in the chamfer."""
    env = gym.make(ENV_ID, config=cfg)
    skill = _PhaseLog(cfg.action, cfg.skill)
    try:
        ep = run_skill_episode(env, skill, SafetyLayer(cfg.safety), seed)
        p = env.unwrapped.params
        return ep.success, skill.phases, float(np.max(np.abs(np.subtract(p.fixture_estimate[:2], p.fixture_pose[:2]))))
    finally:
        env.close()


def test_spiral_search_finds_holes_beyond_the_chamfer_and_is_idle_when_the_peg_drops_in():
    cfg = CellConfig(slice="tight-offset")
    off = replace(cfg, skill=replace(cfg.skill, search=False))
    beyond = [s for s in range(700_000, 700_060) if _search_episode(off, s)[2] > 0.0018][:6]
    assert len(beyond) >= 4  # the large calibration error puts the estimate 1.8 mm+ off on an axis this often
    found = 0
    for seed in beyond:
        ok_off, phases_off, _ = _search_episode(off, seed)
        ok_on, phases_on, _ = _search_episode(cfg, seed)
        assert not ok_off and "search" not in phases_off  # lands beside the hole and pushes in vain
        assert "search" in phases_on  # stalled on the top, so it searched
        found += ok_on
    assert found >= len(beyond) // 2
    # Where the peg drops into the chamfer the search never starts: the same episode to the step.
    ok_on, phases_on, _ = _search_episode(replace(cfg, slice="nominal"), 500)
    ok_off, phases_off, _ = _search_episode(replace(off, slice="nominal"), 500)
    assert ok_on and ok_off and phases_on == phases_off and "search" not in phases_on
