"""Independent evaluator of physical insertion success, from simulator state only.

Owned outside the policy, the reward and any critic: neither `hil.cell.reward_terms`
nor any policy imports this module. The env calls it with true simulator state,
and the evaluator's verdict is what success tables and reports count.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hil.config import EvaluatorConfig

__all__ = ["EvaluatorInput", "Verdict", "judge", "wrap_square_yaw"]


def wrap_square_yaw(angle: float) -> float:
    """Yaw difference of two squares, wrapped to [-π/4, π/4) (a square repeats every 90°)."""
    q = math.pi / 2
    return (angle + q / 2) % q - q / 2


@dataclass(frozen=True)
class EvaluatorInput:
    """True state needed to judge one instant. Positions in m (world), angles in rad."""

    peg_tip: tuple[float, float, float]
    peg_yaw: float
    hole_xy: tuple[float, float]
    hole_top_z: float
    hole_yaw: float
    clearance: float
    protective_stop: bool


@dataclass(frozen=True)
class Verdict:
    success: bool
    depth_m: float  # how far the tip is below the fixture top (negative: above)
    lateral_m: float  # tip distance from the hole axis
    yaw_error_rad: float
    protective_stop: bool
    reason: str


def judge(state: EvaluatorInput, cfg: EvaluatorConfig) -> Verdict:
    """Success = deep enough, on the hole axis within half the clearance, square to it, no stop."""
    dx = state.peg_tip[0] - state.hole_xy[0]
    dy = state.peg_tip[1] - state.hole_xy[1]
    lateral = math.hypot(dx, dy)
    depth = state.hole_top_z - state.peg_tip[2]
    yaw_err = wrap_square_yaw(state.peg_yaw - state.hole_yaw)
    if state.protective_stop:
        reason = "protective stop"
    elif lateral > state.clearance / 2 * math.sqrt(2) + cfg.lateral_slack_m:
        reason = "off the hole axis"
    elif abs(yaw_err) > cfg.yaw_tolerance_rad:
        reason = "yaw misaligned"
    elif depth < cfg.success_depth_m:
        reason = "not deep enough"
    else:
        reason = "inserted"
    return Verdict(
        success=reason == "inserted",
        depth_m=depth,
        lateral_m=lateral,
        yaw_error_rad=yaw_err,
        protective_stop=state.protective_stop,
        reason=reason,
    )
