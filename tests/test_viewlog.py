"""The live rerun view against the offline one, through rerun's own headless sink
(`rerun --port P --save FILE.rrd`, a peer nobody here wrote), and what an unreachable or
vanishing viewer costs: one warning line, never the block."""

import logging
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import demo_signed

RERUN = str(Path(sys.executable).with_name("rerun"))
ENV = {**os.environ, "PYTHONSAFEPATH": "1"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _sink(port: int, path: Path) -> subprocess.Popen:
    """rerun's CLI as a headless viewer: it listens on `port` and saves what arrives to `path`."""
    # Its own session: `rerun` is a Python wrapper that starts the real binary as a child, and a
    # signal must reach both (signalled alone, the wrapper left the binary listening).
    proc = subprocess.Popen([RERUN, "--bind", "127.0.0.1", "--port", str(port), "--save", str(path)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV, start_new_session=True)
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return proc
        except OSError:
            time.sleep(0.2)
    proc.kill()
    raise RuntimeError("the rerun sink did not start")


def _stop(proc: subprocess.Popen) -> None:
    """Ctrl-C to the sink's whole process group (it finishes the file), then make sure it is gone."""
    os.killpg(proc.pid, signal.SIGINT)
    try:
        proc.wait(20)
    except subprocess.TimeoutExpired:
        pass
    try:
        os.killpg(proc.pid, signal.SIGKILL)  # the binary, should it outlive the wrapper
    except ProcessLookupError:
        pass
    proc.wait(5)


def _entities(rrd: Path) -> dict[str, set[str]]:
    """entity path → its component columns, as `rerun rrd print` lists them."""
    out = subprocess.run([RERUN, "rrd", "print", str(rrd)], capture_output=True, text=True, env=ENV, timeout=120)
    assert out.returncode == 0, out.stderr
    found: dict[str, set[str]] = {}
    for line in out.stdout.splitlines():
        if line.startswith("Chunk(") and " - /" in line:
            path, _, cols = line.split(" - ", 1)[1].partition(" - data columns: ")
            if not path.startswith("/__"):
                found.setdefault(path, set()).update(c for c in re.split(r"[,\s]+", cols.strip().strip("[]")) if c)
    return found


@pytest.mark.slow
def test_the_live_stream_holds_the_same_entities_as_the_offline_view(tmp_path):
    port = _free_port()
    live_rrd, offline_rrd, run = tmp_path / "live.rrd", tmp_path / "offline.rrd", tmp_path / "run"
    from hil.budgets.card import DEFAULT_CARD

    card = tmp_path / "card.toml"  # a small evaluation and no cheaper arms: this test is about the view
    card.write_text(DEFAULT_CARD.read_text().replace("eval_episodes = 200", "eval_episodes = 3")
                    .replace("supervised_episodes = 40", "supervised_episodes = 2")
                    .replace("competence_episodes = 50", "competence_episodes = 2")
                    .replace("regression_episodes = 60", "regression_episodes = 2")
                    .replace("shadow_episodes = 20", "shadow_episodes = 2")
                    .replace('run = ["residual-zero", "calibration", "tuning", "dataset", "offline"]', "run = []"))
    demo_signed(card)
    sink = _sink(port, live_rrd)
    try:
        sets = ["actor.mode=residual", "learner.warmup_transitions=100",
                "learner.checkpoint_every_updates=80", "learner.utd=1", "learner.batch_size=64",
                "learner.hidden=[64, 64]", "block.actors=1", "block.total_env_steps=400",
                "viz.camera_every=5", "operator.mode=scripted"]
        r = subprocess.run([sys.executable, "-m", "hil.app.cli", "block", "run", "--out", str(run), "--card", str(card),
                            "--viz", f"live=rerun+http://127.0.0.1:{port}/proxy",
                            *[x for s in sets for x in ("--set", s)]],
                           capture_output=True, text=True, timeout=900, env=ENV)
        assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
        assert "live view: streaming to the rerun viewer" in r.stdout
        report = (run / "report" / "report.md").read_text()
        assert f"streamed live to rerun+http://127.0.0.1:{port}/proxy" in report  # and what it cost, in words
    finally:
        _stop(sink)
    from hil.budgets.viz import write_rerun

    write_rerun(run, str(offline_rrd))
    live, offline = _entities(live_rrd), _entities(offline_rrd)
    assert {"/a0/camera/front", "/a0/camera/wrist", "/a0/force_n", "/a0/reward/total", "/a0/reward/force_penalty",
            "/a0/evaluator_success", "/a0/authority", "/a0/phase", "/a0/action/proposal", "/a0/action/projected",
            "/a0/action/sent", "/a0/tcp", "/learner/loss/critic", "/learner/utd_achieved",
            "/learner/checkpoint_version", "/budget/env_steps"} <= set(live)
    assert any(p.startswith("/a0/trajectory/ep") for p in live)
    live.pop("/report", None)
    offline.pop("/report", None)  # the report exists only after the block: the offline view adds it
    assert live == offline


def test_a_viewer_that_cannot_be_reached_is_one_warning_line(caplog):
    from hil.viewlog import ViewLog

    with caplog.at_level(logging.WARNING, logger="hil.viz"):
        view = ViewLog.live(f"rerun+http://127.0.0.1:{_free_port()}/proxy", "blk", "actor a0")
    assert view is None
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 1 and "no rerun viewer at" in lines[0] and "goes on without it" in lines[0]


def test_a_block_given_an_unreachable_viewer_says_so_once_and_runs_without_it():
    from hil.viewlog import live_viewer

    lines = []
    url = live_viewer(f"live=rerun+http://127.0.0.1:{_free_port()}/proxy", lines.append)
    assert url == "" and len(lines) == 1 and "live view off" in lines[0] and "goes on without it" in lines[0]
    lines.clear()
    assert live_viewer("live=http://nowhere", lines.append) == "" and "not a rerun viewer address" in lines[0]


def test_a_viewer_that_goes_away_is_one_warning_line_and_logging_goes_on_as_a_no_op(tmp_path, caplog, monkeypatch):
    import hil.viewlog as viewlog
    from hil.viewlog import ViewLog

    monkeypatch.setattr(viewlog, "_PROBE_EVERY_S", 0.05)
    port = _free_port()
    sink = _sink(port, tmp_path / "gone.rrd")
    view = ViewLog.live(f"rerun+http://127.0.0.1:{port}/proxy", "blk", "actor a0")
    step = {"next_obs": [0.5, 0.0, 0.1], "force_n": 3.0, "reward": 0.1, "reward_terms": {"force_penalty": 0.0},
            "success": False, "classifier_prob": -1.0, "authority": "policy", "phase": "descend",
            "proposal": [0, 0, 0, 0], "projected": [0, 0, 0, 0], "sent": [0, 0, 0, 0]}
    view.step("a0", 1, step)
    _stop(sink)
    with caplog.at_level(logging.WARNING, logger="hil.viz"):
        deadline, tick = time.monotonic() + 15, 1
        while view.enabled and time.monotonic() < deadline:  # the sink's port may close a moment late
            tick += 1
            view.step("a0", tick, step)
            time.sleep(0.02)
        for _ in range(20):  # and after it went away: nothing more is said
            tick += 1
            view.step("a0", tick, step)
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 1 and "went away" in lines[0]
    assert not view.enabled


def test_an_operator_streams_what_it_sees_live(tmp_path):
    """`hil operator --viz live=URL`: the states it receives (cameras, force, authority, phase)
    under the actor's entities, in rerun's own sink."""
    import json

    from hil.config import load_config
    from inproc import run_in_process_block

    script = tmp_path / "s.jsonl"
    script.write_text(json.dumps({"step": 5, "key": "t"}) + "\n" + json.dumps({"step": 12, "key": "h"}))
    cfg = load_config(overrides=[
        "cell.slice=nominal", "actor.mode=residual", "learner.warmup_transitions=50", "learner.utd=1",
        "learner.batch_size=32", "learner.hidden=[32, 32]", "operator.mode=stub", f"operator.script={script}",
        "operator.view_px=64"])
    port, rrd = _free_port(), tmp_path / "operator.rrd"
    sink = _sink(port, rrd)
    try:
        run_in_process_block(cfg, tmp_path, [("a0", tmp_path / "a0", 30, 0)],
                             operator_viz=f"live=rerun+http://127.0.0.1:{port}/proxy")
    finally:
        _stop(sink)
    entities = _entities(rrd)
    assert {"/a0/camera/front", "/a0/camera/wrist", "/a0/force_n", "/a0/authority", "/a0/phase"} <= set(entities)
    assert entities["/a0/camera/front"] >= {"Image:buffer", "Image:format"}
