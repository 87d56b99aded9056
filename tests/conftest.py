"""Shared fixtures. Importing hil first selects the offscreen GL backend (EGL by default)."""

import hil  # noqa: F401
import pytest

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

