"""The MuJoCo insertion cell; importing this registers `hil/InsertionCell-v0` with Gymnasium."""

from __future__ import annotations

import gymnasium as gym

from hil.cell.env import STATE_DIM, STATE_LAYOUT, CellStepInfo, InsertionCellEnv, SafetyContext, state_slice
from hil.cell.randomization import CellParams, Manifest, load_manifest
from hil.cell.skill import NominalSkill, Phase, SkillConfig

__all__ = [
    "ENV_ID",
    "InsertionCellEnv",
    "CellStepInfo",
    "SafetyContext",
    "STATE_LAYOUT",
    "STATE_DIM",
    "state_slice",
    "CellParams",
    "Manifest",
    "load_manifest",
    "NominalSkill",
    "Phase",
    "SkillConfig",
]

ENV_ID = "hil/InsertionCell-v0"
if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="hil.cell.env:InsertionCellEnv")
