"""No orphans (issue 34): every process of a block dies with its launcher, `--resume` refuses
while one of the earlier run lives, and a SIGTERM in any stage stops every worker with one line."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from test_recovery import SETS, _card, _cleanup, _launch, _pid, _wait


def _children(pid: int) -> set[int]:
    """Every live descendant of `pid`."""
    parent = {}
    for p in os.listdir("/proc"):
        if p.isdigit():
            try:
                parent[int(p)] = int(Path(f"/proc/{p}/stat").read_text().rpartition(")")[2].split()[1])
            except (OSError, ValueError, IndexError):
                continue
    out, todo = set(), [pid]
    while todo:
        q = todo.pop()
        kids = {c for c, pp in parent.items() if pp == q}
        out |= kids
        todo += list(kids)
    return out


def test_resume_refuses_while_a_process_of_the_earlier_run_lives(tmp_path):
    from hil.app.processes import PIDS_FILE, _start_ticks
    from hil.app.stages import resume
    from hil.app.processes import BlockError

    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (tmp_path / PIDS_FILE).write_text(json.dumps({"keeper": {"pid": sleeper.pid,
                                                                 "started": _start_ticks(sleeper.pid)}}))
        with pytest.raises(BlockError, match=rf"still alive \(keeper \(pid {sleeper.pid}\)\); stop it"):
            resume(tmp_path)
    finally:
        sleeper.kill()
        sleeper.wait()
    with pytest.raises(BlockError, match="has no card.toml"):  # gone: the refusal is for the next reason
        resume(tmp_path)


@pytest.mark.slow
def test_a_killed_launcher_leaves_no_process_and_the_block_resumes_to_its_report(tmp_path):
    out = tmp_path / "block"
    sets = SETS + ["block.total_env_steps=1000", "operator.mode=scripted"]
    launcher = _launch(["--out", str(out), "--card", str(_card(tmp_path)), *[x for s in sets for x in ("--set", s)]])
    try:
        _wait("actor a1", lambda: _pid(out, "hil.actors", "a1"), launcher)
        _wait("an episode", lambda: list(out.glob("actors/*/episodes/ep-*.mcap")), launcher)
        block = _children(launcher.pid)
        assert len(block) >= 6  # learner, keeper, two operators, two actors
        launcher.kill()  # SIGKILL: no handler runs
        launcher.wait()
        deadline = time.monotonic() + 5
        while _children(launcher.pid) | {p for p in block if Path(f"/proc/{p}").exists()
                                         and Path(f"/proc/{p}/stat").read_text().split()[2] != "Z"}:
            assert time.monotonic() < deadline, "block processes outlived their launcher by 5 s"
            time.sleep(0.1)
    finally:
        _cleanup(out, launcher)
    resumed = _launch(["--resume", str(out)])
    try:
        text, _ = resumed.communicate(timeout=600)
    finally:
        _cleanup(out, resumed)
    assert resumed.returncode == 0, text[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["transitions"]["match"] and summary["transitions"]["mcap_steps"] == 1000
    assert (out / "report" / "report.md").is_file()


@pytest.mark.slow
def test_sigterm_during_the_arms_stops_every_worker_with_one_line(tmp_path):
    card = _card(tmp_path)
    text = card.read_text().replace('run = []', 'run = ["residual-zero", "tuning"]')
    card.write_text(text)
    from conftest import demo_signed

    demo_signed(card)
    out = tmp_path / "block"
    sets = SETS + ["block.total_env_steps=400", "block.arm_workers=2"]
    launcher = subprocess.Popen([sys.executable, "-m", "hil.app.cli", "block", "run", "--out", str(out), "--card",
                                 str(card), *[x for s in sets for x in ("--set", s)]], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONSAFEPATH": "1"})
    try:
        deadline = time.monotonic() + 400
        while True:  # the arms' worker processes are running
            workers = {p for p in _children(launcher.pid)
                       if b"multiprocessing" in Path(f"/proc/{p}/cmdline").read_bytes()}
            if len(workers) >= 2:
                break
            assert launcher.poll() is None and time.monotonic() < deadline, "the arms did not start"
            time.sleep(0.2)
        launcher.send_signal(signal.SIGTERM)
        _, err = launcher.communicate(timeout=60)
    finally:
        if launcher.poll() is None:
            launcher.kill()
    assert launcher.returncode == 130
    lines = [line for line in err.splitlines() if line.strip()]
    assert "Traceback" not in err and "interrupted" in lines[-1] and "in stage" in lines[-1], err[-2000:]
    time.sleep(1.0)
    assert not {p for p in workers if Path(f"/proc/{p}").exists()}, "arm workers outlived the block"
