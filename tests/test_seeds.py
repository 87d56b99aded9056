"""The seed registry: one named range per use, pairwise disjoint, and no episode any fitting
route runs lands on an evaluation seed."""

import ast
from dataclasses import replace
from pathlib import Path

import pytest

import hil
from hil.seeds import MAX_BLOCK_SEED, SEEDS, overlapping, seed_range, uses

ROOT = Path(hil.__file__).resolve().parent.parent


def test_the_ranges_are_pairwise_disjoint():
    assert overlapping() == []
    # and the check sees an overlap when there is one
    SEEDS["_probe"] = replace(SEEDS["shadow"], name="_probe", start=SEEDS["tuning"].start + 10)
    try:
        assert ("tuning", "_probe") in overlapping()
    finally:
        del SEEDS["_probe"]


def test_per_block_ranges_keep_blocks_apart_and_refuse_what_they_cannot_hold():
    for name in ("training", "demos", "reward-frames"):
        r = seed_range(name)
        first, last = r.seed(0, 0), r.seed(r.stride - 1, r.keys - 1)
        assert first in r and last in r and r.seed(r.stride - 1, 0) < r.seed(0, 1)
        with pytest.raises(IndexError):
            r.seed(r.stride, 0)
        with pytest.raises(IndexError):
            r.seed(0, r.keys)
    from hil.config import BlockConfig, ConfigError

    with pytest.raises(ConfigError, match="block.seed"):
        BlockConfig(seed=MAX_BLOCK_SEED + 1)


def _fitting_episodes(tmp_path):
    """Seeds of real episodes each fitting route runs: demo recording, the tuning search, the
    probe's validation, the competence checks, an actor's first training episode."""
    from hil.actors.evaluate import record_demos
    from hil.budgets.arms.tuning import STABILITY_SEED0, TRAIN_SEED0
    from hil.config import load_config
    from hil.records import read_episode

    cfg = load_config()
    record_demos(cfg, tmp_path / "demos", 2, seed=seed_range("demos").seed(0, MAX_BLOCK_SEED))
    seen = [read_episode(f)[1]["seed"] for f in sorted((tmp_path / "demos").glob("*.mcap"))]
    assert len(seen) == 2
    return seen + [TRAIN_SEED0, STABILITY_SEED0, seed_range("probe").seed(9), seed_range("competence").seed(49),
                   seed_range("training").seed(3, MAX_BLOCK_SEED)]


def test_no_evaluation_seed_is_ever_used_for_fitting(tmp_path):
    evaluated = uses("evaluate") + uses("select")
    assert {r.name for r in evaluated} == {"evaluation", "regression", "validation", "shadow"}
    for seed in _fitting_episodes(tmp_path):
        assert not any(seed in r for r in evaluated), seed
        assert any(seed in r for r in uses("fit")), seed


def test_no_module_sets_a_seed_range_of_its_own():
    """Large seed literals live in the registry only (a new use gets a named range there)."""
    found = []
    for folder in ("hil", "actors", "learner", "rewards", "resets", "operator", "budgets"):
        for f in (ROOT / folder).rglob("*.py"):
            if f.name == "seeds.py":
                continue
            for node in ast.walk(ast.parse(f.read_text())):
                if isinstance(node, ast.keyword) and node.arg in ("seed", "seed0") and isinstance(node.value, ast.Constant) \
                        and isinstance(node.value.value, int) and node.value.value >= 1000:
                    found.append(f"{f.relative_to(ROOT)}:{node.value.lineno}")
                if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "reset" \
                        and any(k.arg == "seed" and isinstance(k.value, ast.BinOp) for k in node.keywords):
                    found.append(f"{f.relative_to(ROOT)}:{node.lineno}")  # an episode seed computed in place
    assert found == []
