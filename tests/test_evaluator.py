"""The evaluator on constructed states, and on the simulator after a real insertion."""

import ast
import math
from pathlib import Path


import hil
from hil.cell import NominalSkill
from hil.config import EvaluatorConfig
from hil.evaluator import EvaluatorInput, judge, wrap_square_yaw

CFG = EvaluatorConfig()
HOLE = dict(hole_xy=(0.55, 0.01), hole_top_z=0.025, hole_yaw=0.2, clearance=0.001)


def _at(dx=0.0, dy=0.0, depth=0.02, yaw=0.2, stop=False):
    return EvaluatorInput(peg_tip=(0.55 + dx, 0.01 + dy, 0.025 - depth), peg_yaw=yaw, protective_stop=stop, **HOLE)


def test_inserted():
    v = judge(_at(dx=0.0003), CFG)
    assert v.success and v.reason == "inserted" and math.isclose(v.depth_m, 0.02)


def test_half_inserted_is_not_success():
    v = judge(_at(depth=0.009), CFG)
    assert not v.success and v.reason == "not deep enough"


def test_beside_the_hole_at_the_right_height_is_not_success():
    v = judge(_at(dx=0.06, depth=0.02), CFG)
    assert not v.success and v.reason == "off the hole axis"


def test_yaw_symmetry_and_misalignment():
    assert judge(_at(yaw=0.2 + math.pi / 2), CFG).success  # a square fits every 90°
    assert judge(_at(yaw=0.35), CFG).reason == "yaw misaligned"
    assert abs(wrap_square_yaw(math.pi / 2 + 0.01) - 0.01) < 1e-12


def test_protective_stop_is_never_success():
    assert judge(_at(stop=True), CFG).reason == "protective stop"


def test_simulated_insertion_is_judged_success(make_env):
    env = make_env()
    skill = NominalSkill(env.cfg.action, env.cfg.skill)
    obs, _ = env.reset(seed=21)
    for _ in range(env.cfg.max_episode_steps):
        obs, _, term, trunc, info = env.step(skill.act(obs["state"]))
        if term or trunc:
            break
    v = info["record"].verdict
    assert v.success and v.depth_m >= CFG.success_depth_m and v.lateral_m < 0.001


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def test_reward_and_skill_do_not_import_the_evaluator():
    root = Path(hil.__file__).parent
    for module in ("cell/reward_terms.py", "cell/skill.py", "safety.py"):
        assert "hil.evaluator" not in _imports(root / module), module
