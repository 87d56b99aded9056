"""The privileged strategy: the nominal skill told the simulator's truth about the part.

It exists to prove that a slice with a part tolerance is solvable at all: it reads how the
episode's part sits in the gripper (`InsertionCellEnv.part_offset`, simulator truth no
policy, reward or arm ever sees) and aligns the part, not the gripper, with the hole. It
runs only in `hil cell check --privileged`; a card that names it as a baseline or an arm is
refused (`PRIVILEGED` is a reserved name, `hil.budgets.card.validate_card`).
"""

from __future__ import annotations

import math

import numpy as np

from hil.cell.layout import TCP_IN_FIXTURE
from hil.cell.skill import NominalSkill

__all__ = ["PRIVILEGED", "PrivilegedSkill"]

PRIVILEGED = "privileged"  # reserved: never a baseline, an arm or a policy file name on a card
_DYAW = TCP_IN_FIXTURE.start + 3  # the state's yaw of the gripper against the estimated hole (rad)
_DXY = slice(TCP_IN_FIXTURE.start, TCP_IN_FIXTURE.start + 2)


class PrivilegedSkill:
    """`NominalSkill` on a state whose tool pose is the part's, computed from the cell's truth.

    `cell`: the unwrapped `InsertionCellEnv` whose episode it acts in (read at every step, as
    the part changes at every reset)."""

    def __init__(self, cell, skill: NominalSkill) -> None:
        self.cell, self.skill = cell, skill

    def reset(self) -> None:
        self.skill.reset()

    @property
    def phase_name(self) -> str:
        return self.skill.phase_name

    def act(self, state: np.ndarray) -> np.ndarray:
        """state (25,) → action (4,): the skill's, with the part's yaw and tip in place of the
        gripper's. The part turned by +δ about the downward tool axis is turned by −δ in world
        yaw; its tip is offset by (x, y) in the tool frame."""
        ox, oy, oyaw = self.cell.part_offset
        if not (ox or oy or oyaw):
            return self.skill.act(state)
        s = np.array(state, dtype=np.float32, copy=True)
        s[_DYAW] = s[_DYAW] - oyaw
        if ox or oy:  # the tool frame's x, y in the estimated fixture frame (tool z points down: y flips)
            rel_yaw = float(state[_DYAW])
            c, sn = math.cos(rel_yaw), math.sin(rel_yaw)
            s[_DXY] = s[_DXY] + np.array([c * ox + sn * oy, sn * ox - c * oy], dtype=np.float32)
        return self.skill.act(s)
