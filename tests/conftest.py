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


# One real block that several tests only read (`hil block run` over zenoh: two actors, the
# scripted supervisor, every arm of the default card at test size). A test that writes into a
# block's folder works on a copy. Tests that use it carry xdist_group("shared_block"), so that
# `pytest -n` runs them on one worker and the block is run once.
@pytest.fixture(scope="session")
def shared_block(tmp_path_factory):
    """(out, stdout, sets) of the shared block: test_block_e2e's small learner and two actors,
    1 200 steps; the default card with Stage B and C, the evaluations and the arms cut to a few
    episodes, and the arm on the online replay too."""
    from test_block_e2e import BLOCK_SMALL, _hil
    from test_budgets import _write_card

    tmp = tmp_path_factory.mktemp("shared-block")
    card = _write_card(tmp / "card.toml", eval_episodes=4, supervised_episodes=3, competence_episodes=3,
                       run='["residual-zero", "calibration", "tuning", "dataset", "offline", "offline-replay"]')
    sets = [x for s in BLOCK_SMALL + ["block.total_env_steps=1200", "block.demo_episodes=4", "block.select_checkpoints=3",
                                "block.select_episodes=2", "operator.mode=scripted"] for x in ("--set", s)]
    r = _hil("block", "run", "--out", str(tmp / "block"), "--card", str(card), *sets, timeout=900)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return tmp / "block", r.stdout, sets
