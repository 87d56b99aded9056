"""The layout's import rule (README, Layout): the core imports no role and no application
module; a role imports no application module. Checked on the source, so it fails at once."""

import ast
import os
import subprocess
import sys
from pathlib import Path

import hil

ROOT = Path(hil.__file__).resolve().parent.parent
FOLDERS = {"hil": "hil", "actors": "hil.actors", "learner": "hil.learner", "rewards": "hil.rewards",
           "resets": "hil.resets", "operator": "hil.operator", "budgets": "hil.budgets"}
ROLES = tuple(v for k, v in FOLDERS.items() if k != "hil")
APP = ("hil.app",)


def _layer(module: str) -> int:
    if module == "hil.app" or module.startswith("hil.app."):
        return 3
    if any(module == r or module.startswith(r + ".") for r in ROLES):
        return 2
    return 1


def _modules():
    for folder, package in FOLDERS.items():
        for f in (ROOT / folder).rglob("*.py"):
            parts = list(f.relative_to(ROOT / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            yield ".".join([package, *parts]), f


def _imports(path: Path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("hil"):
            yield node.module
        elif isinstance(node, ast.Import):
            yield from (a.name for a in node.names if a.name.startswith("hil"))


def test_no_module_imports_a_layer_above_its_own():
    upward = [f"{m} → {t}" for m, f in _modules() for t in _imports(f) if _layer(t) > _layer(m)]
    assert not upward, upward


def test_the_rule_is_checked_on_real_modules():
    layers = {_layer(m) for m, _ in _modules()}
    assert layers == {1, 2, 3}  # the check sees all three layers (it would pass vacuously otherwise)
    assert _layer("hil.app.block") == 3 and _layer("hil.budgets.report") == 2 and _layer("hil.cell.env") == 1


def test_import_hil_registers_the_cell_without_loading_mujoco():
    code = ("import sys, hil, gymnasium as gym; assert 'mujoco' not in sys.modules; "
            "env = gym.make('hil/InsertionCell-v0'); obs, _ = env.reset(seed=0); print(obs['state'].shape)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd="/",
                       env={**os.environ, "PYTHONSAFEPATH": "1"})
    assert r.returncode == 0 and "(25,)" in r.stdout, r.stderr
