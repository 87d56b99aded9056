"""Shared fixtures. Importing hil first selects the offscreen GL backend (EGL by default)."""

import os
import tempfile
from pathlib import Path

import hil  # noqa: F401
import pytest

# The card registry and any owner keys a test makes live in a folder of this test session,
# never in the user's data folder (block processes inherit it).
os.environ["HIL_DATA_DIR"] = tempfile.mkdtemp(prefix="hil-test-data-")

from hil.cell import InsertionCellEnv
from hil.config import CellConfig


@pytest.fixture
def make_env():
    made = []

    def _make(**fields):
        env = InsertionCellEnv(CellConfig(**fields))
        made.append(env)
        return env

    yield _make
    for env in made:
        env.close()



def demo_signed(path: Path) -> Path:
    """Sign an edited card for every owner with the demo keys (the shipped cards' signers): an
    edited card is a new version, and a block refuses it until every owner has signed it."""
    from hil.budgets.card import sign_card_file
    from hil.budgets.owners import OWNER_ROLES

    for role in OWNER_ROLES:
        sign_card_file(path, role, demo=True)
    return path
