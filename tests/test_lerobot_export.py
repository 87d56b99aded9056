"""`hil export lerobot`: a block's demos and interventions as a LeRobotDataset, read back by a
reader nobody here wrote: the lerobot-dataset package (LeRobot's LeRobotDataset), in an
environment of its own (./setup.sh --tests builds .venv/lerobot-reader), through a DataLoader and
with action chunks as an ACT-style trainer asks for them."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hil.config import load_config, to_toml
from hil.records import read_topics

REPO = Path(__file__).parent.parent
READER = REPO / ".venv" / "lerobot-reader" / "bin" / "python"
ENV = {**os.environ, "PYTHONSAFEPATH": "1"}
pytestmark = pytest.mark.skipif(not READER.exists(), reason="./setup.sh --tests builds the LeRobot reader (.venv/lerobot-reader)")


def _hil(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "hil.app.cli", *args], capture_output=True, text=True, timeout=timeout,
                          env=ENV)


def _read(root: Path, chunk: int = 0) -> dict:
    r = subprocess.run([str(READER), str(Path(__file__).parent / "lerobot_reader.py"), str(root), str(chunk)],
                       capture_output=True, text=True, timeout=600, cwd="/tmp", env=ENV)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_demos_with_camera_frames_are_read_back_by_lerobot(tmp_path):
    run = tmp_path / "run"
    sets = ["cell.slice=nominal", "cell.cameras.names=['front', 'wrist']", "cell.cameras.width=48",
            "cell.cameras.height=48"]
    run.mkdir()
    (run / "config.toml").write_text(to_toml(load_config(overrides=sets)))
    r = _hil("demos", "record", "--episodes", "2", "--out", str(run / "demos"), *[x for s in sets for x in ("--set", s)])
    assert r.returncode == 0, r.stderr[-2000:]
    out = tmp_path / "lerobot"
    r = _hil("export", "lerobot", str(run), str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    assert "2 episodes (2 demos, 0 interventions)" in r.stdout and "cameras front, wrist" in r.stdout
    steps, frames = [], []
    for f in sorted((run / "demos").glob("*.mcap")):
        topics = read_topics(f)
        steps += topics["/hil/step"]
        frames += [m for m in topics["/hil/camera"] if m["frame_id"] == "front"]
    seen = _read(out, chunk=5)
    assert seen["episodes"] == 2 and seen["frames"] == len(steps) and seen["fps"] == 10
    assert seen["camera_keys"] == ["observation.images.front", "observation.images.wrist"]
    assert seen["batches"] == -(-len(steps) // 16)  # the DataLoader went through every frame
    items = seen["items"]
    for item, step in zip(items, steps):  # frame by frame what the cell recorded
        np.testing.assert_allclose(item["observation.state"], step["obs"], rtol=1e-6)
        assert item["next.success"] == step["success"] and item["task"].startswith("demonstration")
        assert item["complementary_info.is_intervention"] is False
        assert item["images"]["front"]["shape"] == [3, 48, 48]
    # the chunk LeRobot assembles for frame 0 is the next five actions sent, as recorded
    np.testing.assert_allclose(items[0]["action"], [s["sent"] for s in steps[:5]], rtol=1e-6)
    assert items[len(steps) - 1]["action_is_pad"] == [False, True, True, True, True]  # the episode's end
    import base64

    first = np.frombuffer(base64.b64decode(frames[0]["data"]), np.uint8).reshape(48, 48, 3)
    np.testing.assert_allclose(items[0]["images"]["front"]["first_pixel"], first[0, 0] / 255.0, atol=1e-6)
    assert items[0]["images"]["front"]["mean"] == pytest.approx(first.mean() / 255.0, abs=1e-4)
    again = _hil("export", "lerobot", str(run), str(out))
    assert again.returncode == 2 and "never overwrites" in again.stderr  # nothing is overwritten


@pytest.mark.slow
@pytest.mark.xdist_group("shared_block")
def test_a_blocks_interventions_are_exported_as_the_supervisors_corrections(shared_block, tmp_path):
    out_dir, _, _ = shared_block
    out = tmp_path / "lerobot"
    r = _hil("export", "lerobot", str(out_dir), str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    stretches, demos = [], sorted((out_dir / "demos").glob("*.mcap"))
    for f in sorted(out_dir.glob("actors/*/episodes/*.mcap")):
        run: list = []
        for s in [*read_topics(f).get("/hil/step", []), None]:
            if s is not None and s["intervened"]:
                run.append(s)
            elif run:
                stretches.append(run)
                run = []
    assert stretches, "the shared block's supervisor took over"
    seen = _read(out)
    assert seen["episodes"] == len(demos) + len(stretches)
    corrections = [i for i in seen["items"] if i["complementary_info.is_intervention"]]
    assert len(corrections) == sum(len(s) for s in stretches)
    assert {i["task"] for i in corrections} == {"intervention: the supervisor's correction"}
    flat = [s for run in stretches for s in run]
    for item, step in zip(corrections, flat):
        np.testing.assert_allclose(item["action"], step["sent"], rtol=1e-6)
        np.testing.assert_allclose(item["observation.state"], step["obs"], rtol=1e-6)
