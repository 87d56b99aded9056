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


def _alive(pid: int) -> bool:
    """Running (not gone, not a zombie waiting for its parent)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0] != "Z"
    except OSError:
        return False


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


def _resume_to_its_report(out: Path, steps: int) -> None:
    """`hil block run --resume DIR` ends rc 0, matching at `steps`, with its report."""
    resumed = _launch(["--resume", str(out)])
    try:
        text, _ = resumed.communicate(timeout=600)
    finally:
        _cleanup(out, resumed)
    assert resumed.returncode == 0, text[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["transitions"]["match"] and summary["transitions"]["mcap_steps"] == steps
    assert (out / "report" / "report.md").is_file()


def test_resume_refuses_while_a_process_of_the_earlier_run_lives(tmp_path):
    from hil.app.processes import BlockError
    from hil.app.stages import resume
    from hil.proc import PIDS_FILE, start_ticks

    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (tmp_path / PIDS_FILE).write_text(json.dumps({"keeper": {"pid": sleeper.pid,
                                                                 "started": start_ticks(sleeper.pid)}}))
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
    sets = SETS + ["block.total_env_steps=600", "operator.mode=scripted"]
    launcher = _launch(["--out", str(out), "--card", str(_card(tmp_path)), *[x for s in sets for x in ("--set", s)]])
    try:
        _wait("actor a1", lambda: _pid(out, "hil.actors", "a1"), launcher)
        _wait("an episode", lambda: list(out.glob("actors/*/episodes/ep-*.mcap")), launcher)
        block = _children(launcher.pid)
        assert len(block) >= 6  # learner, keeper, two operators, two actors
        launcher.kill()  # SIGKILL: no handler runs
        launcher.wait()
        deadline = time.monotonic() + 5
        while left := {p for p in block if _alive(p)}:
            assert time.monotonic() < deadline, f"block processes outlived their launcher by 5 s: " \
                                                f"{[_cmdline(p)[:80] for p in left]}"
            time.sleep(0.1)
    finally:
        _cleanup(out, launcher)
    _resume_to_its_report(out, 600)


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
            workers = {p for p in _children(launcher.pid) if b"multiprocessing" in _cmdline(p)}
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
    left = {p for p in workers if _alive(p)}
    assert not left, f"arm workers outlived the block: {[_cmdline(p)[:120] for p in left]}"


@pytest.mark.slow
def test_a_full_disk_stops_the_block_in_one_line_and_resume_finishes_it_after_space_is_freed(tmp_path):
    """On a tmpfs of its own, filled to the last byte mid-training: no restart into the full
    disk, one line that says where and what to do, and `--resume` once space is back."""
    disk = tmp_path / "disk"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=400m", "tmpfs", str(disk)]).returncode != 0:
        pytest.skip("no tmpfs mount here (needs root)")
    try:
        out = disk / "block"
        sets = SETS + ["block.total_env_steps=800"]
        launcher = _launch(["--out", str(out), "--card", str(_card(tmp_path)),
                            *[x for s in sets for x in ("--set", s)]])
        try:
            _wait("training", lambda: len(list(out.glob("actors/*/episodes/ep-*.mcap"))) >= 3, launcher)
            filler = disk / "filler"
            subprocess.run(["dd", "if=/dev/zero", f"of={filler}", "bs=1M"], capture_output=True)  # until ENOSPC
            text, _ = launcher.communicate(timeout=300)
        finally:
            _cleanup(out, launcher)
        assert launcher.returncode == 1, text[-3000:]
        last = [line for line in text.splitlines() if line.startswith("hil block run:")]
        assert len(last) == 1 and "disk full at" in last[0] and "--resume" in last[0], text[-3000:]
        assert "RESTART" not in text and "Traceback" not in text
        filler.unlink()
        _resume_to_its_report(out, 800)
    finally:
        subprocess.run(["umount", "-l", str(disk)])
