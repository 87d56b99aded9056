"""The validated nominal skill: approach, align, descend, insert.

It sees only what a policy sees (the state vector, so the fixture pose is the
calibrated estimate) and acts through the same normalized action interface. It is
the demo source, the base of residual policies (`a = a_nominal + α(phase)·δa`) and
the scripted supervisor's correction. Under a calibration error larger than the
clearance plus chamfer it lands beside the hole; with `search` on (the default) it then
runs the usual industrial spiral search around the estimate, pressing lightly, until
the peg drops into the chamfer, and finishes the insert about the point where it
dropped. Jams in the chamfer and holes far beyond it remain: that slice is where
learning may add value.
"""

from __future__ import annotations

import enum
import math

import numpy as np

from hil.cell.env import state_slice
from hil.config import ActionConfig, SkillConfig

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


class NominalSkill:
    """Stateful (phase, search) map from a state vector (25,) to an action (4,) in [-1, 1]."""

    def __init__(self, action: ActionConfig | None = None, cfg: SkillConfig | None = None) -> None:
        self.action = action or ActionConfig()
        self.cfg = cfg or SkillConfig()
        self.reset()

    def reset(self) -> None:
        self.phase = Phase.APPROACH
        self.searching = False  # spiral search on the fixture top (a part of INSERT)
        self._stalled = 0  # consecutive insert steps pressing on the top
        self._theta = 0.0  # spiral angle, rad
        self._anchor = (0.0, 0.0)  # insert aim in the estimated fixture frame (m): the estimate, or where the peg dropped

    @property
    def phase_name(self) -> str:
        return "search" if self.searching else self.phase.name.lower()

    def _insert_aim(self, dx: float, dy: float, dz: float, force: float) -> tuple[float, float, float]:
        """Lateral aim (m, fixture frame) and the force below which the insert pushes down (N)."""
        c = self.cfg
        if dz < -c.search_drop_m:  # in the chamfer or the hole
            if self.searching:  # found it: finish about where the peg dropped
                self._anchor = (dx, dy)
                self.searching = False
            return (*self._anchor, c.push_force_n)
        if not c.search:
            return (*self._anchor, c.push_force_n)
        self._stalled = self._stalled + 1 if force >= c.search_stall_force_n else 0
        if self._stalled >= c.search_stall_steps:
            self.searching = True
        if not self.searching:
            return (*self._anchor, c.push_force_n)
        # Archimedean spiral r = pitch·θ/2π about the estimate, about `search_step_m` of arc per step.
        radius = c.search_pitch_m * self._theta / (2 * math.pi)
        self._theta += c.search_step_m / max(radius, c.search_pitch_m / 2)
        radius = c.search_pitch_m * self._theta / (2 * math.pi)
        if radius > c.search_radius_m:
            self._theta, radius = 0.0, 0.0
        self._anchor = (radius * math.cos(self._theta), radius * math.sin(self._theta))
        return (*self._anchor, c.search_force_n)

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
            aim_x, aim_y, push_n = self._insert_aim(dx, dy, dz, force)
            dz_cmd = -c.insert_speed_m if force < push_n else c.insert_speed_m / 2
            dx_cmd, dy_cmd = aim_x - dx, aim_y - dy
        # Fixture-frame lateral command to world frame.
        yaw = float(state[_EST][2])
        cy, sy = math.cos(yaw), math.sin(yaw)
        wx, wy = cy * dx_cmd - sy * dy_cmd, sy * dx_cmd + cy * dy_cmd
        g = c.gain
        s_pos, s_yaw = self.action.scale_pos_m, self.action.scale_yaw_rad
        hold_yaw = c.insert_holds_yaw and self.phase == Phase.INSERT
        action = np.array([g * wx / s_pos, g * wy / s_pos, dz_cmd / s_pos if self.phase == Phase.INSERT else g * dz_cmd / s_pos,
                           0.0 if hold_yaw else -g * dyaw / s_yaw])
        return np.clip(action, -1.0, 1.0).astype(np.float32)
