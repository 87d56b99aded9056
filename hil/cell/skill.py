"""The validated nominal skill: approach, align, descend, insert.

It sees only what a policy sees (the state vector, so the fixture pose is the
calibrated estimate) and acts through the same normalized action interface. It is
the demo source, the base of residual policies (`a = a_nominal + α(phase)·δa`) and
the scripted supervisor's correction. Under a calibration error larger than the
clearance plus chamfer it lands beside the hole and pushes in vain: that slice is
where learning may add value.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from hil.cell.env import state_slice
from hil.config import ActionConfig

__all__ = ["Phase", "SkillConfig", "NominalSkill"]

_REL = state_slice("tcp_in_fixture")
_VEL = state_slice("tcp_linvel")
_EST = state_slice("fixture_estimate")
_WRENCH = state_slice("wrench")


class Phase(enum.IntEnum):
    APPROACH = 0
    ALIGN = 1
    DESCEND = 2
    INSERT = 3


@dataclass(frozen=True)
class SkillConfig:
    hover_m: float = 0.015  # above the fixture top while aligning
    contact_m: float = 0.002  # where the slow insert phase starts
    approach_tol_m: float = 0.002
    align_tol_m: float = 0.0003
    yaw_tol_rad: float = 0.01
    settle_speed: float = 0.01  # m/s below which the TCP counts as settled
    gain: float = 0.8  # fraction of the remaining error commanded per step
    insert_speed_m: float = 0.003  # per step, downwards
    descend_speed_m: float = 0.006
    push_force_n: float = 15.0  # insert pushes down only while the wrist force is below this


class NominalSkill:
    """Stateful (the phase) map from a state vector (25,) to an action (4,) in [-1, 1]."""

    def __init__(self, action: ActionConfig | None = None, cfg: SkillConfig | None = None) -> None:
        self.action = action or ActionConfig()
        self.cfg = cfg or SkillConfig()
        self.phase = Phase.APPROACH

    def reset(self) -> None:
        self.phase = Phase.APPROACH

    def act(self, state: np.ndarray) -> np.ndarray:
        c = self.cfg
        dx, dy, dz, dyaw = (float(v) for v in state[_REL])
        speed = float(np.linalg.norm(state[_VEL]))
        lateral = math.hypot(dx, dy)
        if self.phase == Phase.APPROACH and lateral < c.approach_tol_m and abs(dz - c.hover_m) < 0.003:
            self.phase = Phase.ALIGN
        if self.phase == Phase.ALIGN and lateral < c.align_tol_m and abs(dyaw) < c.yaw_tol_rad and speed < c.settle_speed:
            self.phase = Phase.DESCEND
        if self.phase == Phase.DESCEND and dz < c.contact_m + 0.0005:
            self.phase = Phase.INSERT

        if self.phase in (Phase.APPROACH, Phase.ALIGN):
            # The hover height clears the fixture top, so x, y and z can move together.
            dx_cmd, dy_cmd, dz_cmd = -dx, -dy, c.hover_m - dz
        elif self.phase == Phase.DESCEND:
            dx_cmd, dy_cmd = -dx, -dy
            dz_cmd = max(-c.descend_speed_m, c.contact_m - dz)
        else:
            force = float(np.linalg.norm(state[_WRENCH][:3]))
            dz_cmd = -c.insert_speed_m if force < c.push_force_n else c.insert_speed_m / 2
            dx_cmd, dy_cmd = -dx, -dy
        # Fixture-frame lateral command to world frame.
        yaw = float(state[_EST][2])
        cy, sy = math.cos(yaw), math.sin(yaw)
        wx, wy = cy * dx_cmd - sy * dy_cmd, sy * dx_cmd + cy * dy_cmd
        g = c.gain
        s_pos, s_yaw = self.action.scale_pos_m, self.action.scale_yaw_rad
        action = np.array([g * wx / s_pos, g * wy / s_pos, dz_cmd / s_pos if self.phase == Phase.INSERT else g * dz_cmd / s_pos,
                           -g * dyaw / s_yaw])
        return np.clip(action, -1.0, 1.0).astype(np.float32)
