"""gym-hil (LeRobot's HIL-SERL envs, 0.1.14, installed by ./setup.sh without its dependencies) as a
peer env: its PandaPickCube-v0 under MuJoCo 4 through hil.gym_hil's shim, with its kwargs, its
nested Dict observation and its info["succeed"], through hil's adapter and through a block."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("gym_hil", reason="./setup.sh installs gym-hil (pip install --no-deps gym-hil==0.1.14)")

from hil.config import load_config  # noqa: E402

REPO = Path(__file__).parent.parent
ENV_ID = "hil.gym_hil:gym_hil/PandaPickCube-v0"


def test_gym_hil_steps_under_mujoco_4_with_its_cameras_as_frames():
    import mujoco

    from hil.actors.build import dims, make_env

    with pytest.raises(AttributeError):  # why the shim exists: the call gym-hil makes is gone
        mujoco.MjData(mujoco.MjModel.from_xml_string("<mujoco/>")).qM
    cfg = load_config(overrides=[f"actor.env_id={ENV_ID}", "actor.success_from=succeed",
                                 "actor.env_kwargs.image_obs=true"])
    import hil.gym_hil

    assert hil.gym_hil.PATCHED
    env = make_env(cfg)
    assert env.image_names == ("pixels/front", "pixels/wrist") and dims(cfg) == (18, 4)
    obs, _ = env.reset(seed=0)
    first = obs["pixels/front"].copy()
    for _ in range(3):  # the operational-space controller runs each step (the call the shim rewrote)
        obs, reward, terminated, truncated, info = env.step(np.array([0.0, 0.0, -1.0, 0.0], np.float32))
    assert obs["state"].shape == (18,) and np.isfinite(obs["state"]).all()
    assert obs["pixels/wrist"].shape == (128, 128, 3) and obs["pixels/front"].std() > 5  # a rendered scene
    assert not np.array_equal(first, obs["pixels/front"])  # the arm moved in the picture
    assert "succeed" in info and info["record"].verdict.success == bool(info["succeed"])
    env.close()


@pytest.mark.slow
def test_gym_hil_pick_cube_runs_through_hil_block_run(tmp_path):
    out = tmp_path / "block"
    r = subprocess.run([sys.executable, "-m", "hil.app.cli", "block", "run", str(REPO / "hil" / "configs" / "gym-hil.toml"),
                        "--card", str(REPO / "budgets" / "cards" / "gym-hil.toml"), "--out", str(out),
                        "--set", "block.total_env_steps=600", "--set", "learner.warmup_transitions=300",
                        "--set", "actor.random_steps=300", "--set", "block.select_checkpoints=1"],
                       capture_output=True, text=True, timeout=600, env={**os.environ, "PYTHONSAFEPATH": "1"})
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["transitions"]["match"] and summary["transitions"]["received_deduplicated"] == 600
    report = json.loads((out / "report" / "report.json").read_text())
    assert report["env"] == {"id": ENV_ID, "kwargs": {"image_obs": False}, "success": "info['succeed']"}
    assert report["verdict"] in ("REVISE", "NO_RL")  # a stock env is never promoted
    assert report["success"]["pick-cube"]["baseline"]["episodes"] == 10
    from hil.records import read_episode

    steps = [s for f in sorted((out / "actors").rglob("*.mcap")) for s in read_episode(f)[0]]
    assert len(steps) == 600 and {len(s["obs"]) for s in steps} == {21}  # agent_pos 18 + the cube's 3
    assert {s["episode"] for s in steps} == set(range(1, 7))  # gym-hil's 100-step episodes
