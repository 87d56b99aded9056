"""The nominal skill solves the nominal bin and fails measurably more on the failure slice."""

import gymnasium as gym

from hil.cell import ENV_ID, NominalSkill
from hil.cell.rollout import run_slice
from hil.config import CellConfig
from hil.safety import SafetyLayer


def _rate(slice_name: str, n: int) -> float:
    cfg = CellConfig(slice=slice_name)
    env = gym.make(ENV_ID, config=cfg)
    try:
        result = run_slice(env, NominalSkill(cfg.action, cfg.skill), SafetyLayer(cfg.safety), range(500, 500 + n))
    finally:
        env.close()
    assert sum(result.reasons.values()) == n
    return result.rate


def test_nominal_bin_nearly_always_and_failure_slice_much_less():
    nominal = _rate("nominal", 20)
    failure = _rate("tight-offset", 20)
    assert nominal >= 0.9
    assert failure <= nominal - 0.3
