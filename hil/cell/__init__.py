"""The MuJoCo insertion cell (`hil/InsertionCell-v0`, registered by `import hil`) and its public protocol.

The state layout (`hil.cell.layout`) and the protocol (`hil.cell.protocol`) import no
MuJoCo; the env, the skill and the manifest load on first use of their names here.
"""

from __future__ import annotations

import importlib

from hil import ENV_ID
from hil.cell.layout import STATE_DIM, STATE_LAYOUT, state_slice
from hil.cell.protocol import Cell, SafetyCell, SafetyContext, cell_of, safety_cell_of

__all__ = [
    "ENV_ID",
    "InsertionCellEnv",
    "CellStepInfo",
    "SafetyContext",
    "Cell",
    "SafetyCell",
    "cell_of",
    "safety_cell_of",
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

_LAZY = {"InsertionCellEnv": "hil.cell.env", "CellStepInfo": "hil.cell.env", "CellParams": "hil.cell.randomization",
         "Manifest": "hil.cell.randomization", "load_manifest": "hil.cell.randomization",
         "NominalSkill": "hil.cell.skill", "Phase": "hil.cell.skill", "SkillConfig": "hil.cell.skill"}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'hil.cell' has no attribute {name!r}")
