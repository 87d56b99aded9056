"""The supervisor's teleop window from a scripted session: a real actor in the MuJoCo cell
renders the cameras because the window asks for them, and the window (a real X window under
Xvfb, or SDL's offscreen driver where Xvfb is missing) shows the cameras, the force trace with
its limit and who holds authority. The screenshots are kept as test artefacts
($HIL_TEST_ARTIFACTS, default tests/artifacts/)."""

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hil.config import load_config
from inproc import run_in_process_block

ARTIFACTS = Path(os.environ.get("HIL_TEST_ARTIFACTS", Path(__file__).parent / "artifacts"))


@pytest.fixture
def display(monkeypatch):
    """DISPLAY of a fresh Xvfb server when Xvfb is installed, else SDL's offscreen driver."""
    xvfb = shutil.which("Xvfb")
    if xvfb is None:
        monkeypatch.delenv("DISPLAY", raising=False)
        monkeypatch.setenv("SDL_VIDEODRIVER", "offscreen")
        yield "offscreen"
        return
    number = 90 + os.getpid() % 800
    server = subprocess.Popen([xvfb, f":{number}", "-screen", "0", "1280x800x24", "-nolisten", "tcp"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 10
    while not Path(f"/tmp/.X11-unix/X{number}").exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    monkeypatch.setenv("DISPLAY", f":{number}")
    monkeypatch.setenv("SDL_VIDEODRIVER", "x11")
    try:
        yield f"Xvfb :{number}"
    finally:
        server.terminate()
        server.wait(10)


def _png(path: Path) -> np.ndarray:
    import pygame

    return pygame.surfarray.array3d(pygame.image.load(str(path))).swapaxes(0, 1)  # (H, W, 3)


def _near(region: np.ndarray, color, tol: int = 12) -> int:
    return int((np.abs(region.astype(int) - np.array(color)).max(-1) <= tol).sum())


def test_the_window_shows_cameras_force_trace_and_authority_from_a_scripted_session(tmp_path, display):
    from hil.operator.window import AUTHORITY_COLORS

    script = tmp_path / "session.jsonl"
    lines = [{"step": 6, "screenshot": "policy.png"}, {"step": 8, "key": "t"},
             {"step": 8, "key": "up", "action": "down"}, {"step": 20, "screenshot": "operator.png"},
             {"step": 24, "key": "up", "action": "up"}, {"step": 24, "key": "h"}]
    script.write_text("\n".join(json.dumps(x) for x in lines))
    cfg = load_config(overrides=[
        "cell.slice=nominal", "actor.mode=residual", "learner.warmup_transitions=50", "learner.utd=1",
        "learner.batch_size=32", "learner.hidden=[32, 32]", "operator.mode=stub", f"operator.script={script}",
        "operator.window=true", "operator.window_size=[1000, 600]", "operator.view_px=192"])
    _, statuses = run_in_process_block(cfg, tmp_path, [("a0", tmp_path / "a0", 40, 0)])
    screens = tmp_path / "operators" / "a0" / "screens"
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    for name in ("policy.png", "operator.png"):
        shutil.copy(screens / name, ARTIFACTS / f"teleop-window-{name}")
    view = statuses[0]["supervisor_view"]
    assert view["frames"] >= 30 and view["render_s"] > 0  # rendered for the window, step by step
    for name, authority in (("policy.png", "policy"), ("operator.png", "operator")):
        img = _png(screens / name)
        assert img.shape == (600, 1000, 3), (display, img.shape)
        banner = img[5:40, 5:600]
        assert _near(banner, AUTHORITY_COLORS[authority]) > 0.5 * banner.shape[0] * banner.shape[1], (name, display)
        other = "operator" if authority == "policy" else "policy"
        assert _near(banner, AUTHORITY_COLORS[other]) == 0
        # both cameras: a rendered scene (many distinct colours), not the empty panel
        side = min((620 - 36) // 2, 600 - 54 - 70)
        for x0 in (12, 12 + side + 12):
            cam = img[54 + 12 + 10:54 + 12 + side - 10, x0 + 10:x0 + side - 10]
            assert cam.reshape(-1, 3).std(0).mean() > 10, (name, x0)
            assert len(np.unique(cam.reshape(-1, 3), axis=0)) > 200
        right = img[60:300, 628:990]
        assert _near(right, (230, 50, 50), tol=20) > 100  # the protective-stop limit line (and its label)
        assert _near(right, (120, 200, 255), tol=20) > 20  # the force trace


def test_without_a_display_the_teleop_window_falls_back_with_a_clear_line_not_a_traceback(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "SDL_VIDEODRIVER", "WAYLAND_DISPLAY")}
    env["SDL_VIDEODRIVER"] = "x11"  # what a desktop would use; there is no X server to reach
    env["PYTHONSAFEPATH"] = "1"
    code = ("import sys; from hil.config import load_config; from hil.operator.process import _supervisor\n"
            "sup = _supervisor(load_config(), 'a0', 'teleop', 'op-a0', None)\n"
            "sup.window.draw(None, sup.core); print('drawn', type(sup.window).__name__)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "drawn TeleopWindow" in r.stdout
    assert "falling back to the headless stub path" in r.stderr and "Traceback" not in r.stderr
    assert len([line for line in r.stderr.splitlines() if "teleop window cannot open" in line]) == 1
