"""Blocks that survive crashes, over real processes: the launcher restarts an actor killed
mid-episode and a learner killed mid-checkpoint, and `--resume` completes a stopped block."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil.budgets.card import DEFAULT_CARD
from hil.records import read_episode

from conftest import demo_signed

ENV = {**os.environ, "PYTHONSAFEPATH": "1"}
# The learner's updates pace the actors (flow control), so an episode lasts seconds and an
# open episode file has reached the disk when the test kills its writer: ~30 env steps/s on a
# 2-core AVX2 host, ~60 on an AVX-512 one (a 256-wide learner at UTD 4 took 2.3x as long).
SETS = ["actor.mode=residual", "learner.warmup_transitions=100", "learner.utd=2",
        "learner.batch_size=256", "learner.hidden=[128, 128]", "learner.checkpoint_every_updates=200",
        "actor.max_lead_steps=40", "block.actors=2", "block.select_checkpoints=2",
        "block.select_episodes=2", "block.restart_backoff_s=0.5"]


def _card(tmp_path: Path) -> Path:
    card = tmp_path / "card.toml"
    card.write_text(DEFAULT_CARD.read_text().replace("eval_episodes = 200", "eval_episodes = 4")
                    .replace("supervised_episodes = 40", "supervised_episodes = 2")
                    .replace("competence_episodes = 50", "competence_episodes = 2")
                    .replace("regression_episodes = 60", "regression_episodes = 1")
                    .replace("shadow_episodes = 20", "shadow_episodes = 1").replace(
                        'run = ["residual-zero", "calibration", "tuning", "dataset", "offline"]', "run = []"))
    demo_signed(card)
    return card


def _launch(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "hil.app.cli", "block", "run", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=ENV)


def _pid(out: Path, *words: str) -> int | None:
    """The block process whose command line names `out` and every word."""
    for proc in os.listdir("/proc"):
        if proc.isdigit():
            try:
                cmd = open(f"/proc/{proc}/cmdline", "rb").read().split(b"\0")
            except OSError:
                continue
            text = [c.decode() for c in cmd]
            if any(str(out) in c for c in text) and all(w in text for w in words) and "hil.app.cli" not in text:
                return int(proc)
    return None


def _wait(what: str, cond, launcher: subprocess.Popen, timeout: float = 240.0, every: float = 0.05):
    deadline = time.monotonic() + timeout
    while True:
        got = cond()
        if got:
            return got
        assert launcher.poll() is None, f"the block ended while waiting for {what}:\n{launcher.stdout.read()[-3000:]}"
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(every)


def _open_episode_with_data(folder: Path):
    """The actor's newest episode file, if it is still open and already holds steps on disk."""
    files = sorted(folder.glob("ep-*.mcap"))
    if len(files) < 2:
        return None
    steps, record = read_episode(files[-1])
    return files[-1] if record is None and len(steps) >= 5 else None


def _cleanup(out: Path, launcher: subprocess.Popen) -> None:
    if launcher.poll() is None:
        launcher.kill()
    for _ in range(3):
        pid = _pid(out)
        if pid is None:
            break
        os.kill(pid, signal.SIGKILL)


@pytest.mark.slow
def test_a_block_restarts_a_killed_actor_and_a_killed_learner_and_ends_matching(tmp_path):
    out = tmp_path / "block"
    launcher = _launch(["--out", str(out), "--card", str(_card(tmp_path)),
                        *[x for s in SETS + ["block.total_env_steps=1000"] for x in ("--set", s)]])
    try:
        episodes = out / "actors" / "a0" / "episodes"
        a0 = _wait("actor a0", lambda: _pid(out, "hil.actors", "a0"), launcher)
        partial = _wait("an open episode of a0 on disk", lambda: _open_episode_with_data(episodes), launcher)
        os.kill(a0, signal.SIGKILL)  # mid-episode, without warning
        _wait("a0's restart", lambda: (out / "restarts.jsonl").is_file(), launcher)
        ckpts = out / "learner" / "checkpoints"
        _wait("a persisted learner state", lambda: list(ckpts.glob("state-*")), launcher)
        seen = {p.name for p in ckpts.glob("policy-*")}

        def new_policy():  # kill the learner the moment a new checkpoint's policy file appears
            fresh = [p.name for p in ckpts.glob("policy-*") if p.name not in seen]
            return fresh[0] if fresh else None

        fresh = _wait("a new checkpoint", new_policy, launcher, every=0.001)
        os.kill(_pid(out, "hil.learner"), signal.SIGKILL)
        cut_short = not (ckpts / fresh.replace("policy-", "state-")).exists()
        text, _ = launcher.communicate(timeout=600)
    finally:
        _cleanup(out, launcher)
    assert launcher.returncode == 0, text[-4000:]
    summary = json.loads((out / "summary.json").read_text())
    t = summary["transitions"]
    # Nothing lost or counted twice: the learner holds exactly the steps of the complete episodes.
    assert t["match"] and t["received_deduplicated"] == t["mcap_steps"] == 1000, t
    a0 = summary["actors"]["a0"]
    assert a0["incarnations"] == 2 and a0["mcap_partial_steps"] > 0 and a0["sent_transitions"] == 500
    assert summary["actors"]["a1"]["incarnations"] == 1  # the other actor went on undisturbed
    steps, record = read_episode(partial)  # the killed episode: readable, cut at its last flush
    assert record is None and [s["step"] for s in steps] == list(range(1, len(steps) + 1))
    assert sorted(f.name for f in episodes.glob("ep-*.mcap")) == [f"ep-{i:06d}.mcap" for i in
                                                                  range(1, a0["mcap_episodes"] + 1)]
    assert summary["restarts"]["by_process"] == {"a0": 1, "learner": 1}
    learner = json.loads((out / "learner" / "status.json").read_text())
    assert learner["resumed_from"] is not None and learner["version"] > learner["resumed_from"]
    if cut_short:  # the policy file written before the kill is set aside, not overwritten
        assert learner["orphaned_files"] >= 1 and list((out / "learner" / "orphaned").rglob(fresh))
    assert not summary["checkpoints"]["unknown_swapped"]
    assert "RESTART: a0" in text and "RESTART: learner" in text
    assert "2 process restarts" in (out / "report" / "report.md").read_text()


@pytest.mark.slow
def test_resume_completes_a_stopped_block_under_its_own_id(tmp_path):
    out = tmp_path / "block"
    sets = SETS + ["block.total_env_steps=800", "block.demo_episodes=2"]
    launcher = _launch(["--out", str(out), "--card", str(_card(tmp_path)), *[x for s in sets for x in ("--set", s)]])
    try:
        _wait("a few episodes", lambda: len(list(out.glob("actors/*/episodes/ep-*.mcap"))) >= 4, launcher)
        frozen = (out / "config.toml").read_text()
        demos = sorted((out / "demos").glob("*.mcap"))
        demo_times = [f.stat().st_mtime_ns for f in demos]
        launcher.send_signal(signal.SIGTERM)  # stopped mid-training
        text, _ = launcher.communicate(timeout=120)
    finally:
        _cleanup(out, launcher)
    assert launcher.returncode != 0 and "interrupted" in text and not (out / "summary.json").exists()
    refused = subprocess.run([sys.executable, "-m", "hil.app.cli", "block", "run", "--resume", str(out), "--set",
                              "block.seed=3"], capture_output=True, text=True, env=ENV)
    assert refused.returncode == 2 and "takes no CONFIG" in refused.stderr
    resumed = _launch(["--resume", str(out)])
    try:
        text, _ = resumed.communicate(timeout=600)
    finally:
        _cleanup(out, resumed)
    assert resumed.returncode == 0, text[-4000:]
    assert "resuming block" in text
    assert (out / "config.toml").read_text() == frozen  # the same frozen config, so the same block id
    assert [f.stat().st_mtime_ns for f in sorted((out / "demos").glob("*.mcap"))] == demo_times  # not re-recorded
    summary = json.loads((out / "summary.json").read_text())
    t = summary["transitions"]
    assert t["match"] and t["received_deduplicated"] == t["mcap_steps"] == 800, t
    assert all(a["incarnations"] == 2 for a in summary["actors"].values())
    learner = json.loads((out / "learner" / "status.json").read_text())
    assert learner["resumed_from"] is not None
    again = subprocess.run([sys.executable, "-m", "hil.app.cli", "block", "run", "--resume", str(out)],
                           capture_output=True, text=True, env=ENV)
    assert again.returncode == 1 and "finished block" in again.stderr


def _open_takeover(folder: Path):
    """The actor's open episode file while an operator holds authority in it (on disk so far)."""
    from hil.records import AUTHORITY_TOPIC, read_topics

    files = sorted(folder.glob("ep-*.mcap"))
    if not files:
        return None
    kinds = [e["kind"] for e in read_topics(files[-1]).get(AUTHORITY_TOPIC, [])]
    return files[-1] if kinds.count("controller_acceptance") > kinds.count("handback_approval") else None


@pytest.mark.slow
def test_an_operator_killed_mid_takeover_leaves_a_safe_hold_and_nothing_half_applied_in_replay(tmp_path):
    from hil.records import AUTHORITY_TOPIC, STEP_TOPIC, read_topics

    out = tmp_path / "block"
    sets = [s for s in SETS if not s.startswith("block.actors")] + [
        "block.actors=1", "block.total_env_steps=900", "operator.mode=scripted", "cell.slice=tight-offset",
        'operator.supervisor.preset="oracle"', "operator.reply_timeout_s=0.5"]
    launcher = _launch(["--out", str(out), "--card", str(_card(tmp_path)), *[x for s in sets for x in ("--set", s)]])
    try:
        op = _wait("the operator", lambda: _pid(out, "hil.operator.process"), launcher)
        episode = _wait("a takeover on disk", lambda: _open_takeover(out / "actors" / "a0" / "episodes"), launcher,
                        every=0.02)
        os.kill(op, signal.SIGKILL)  # mid-takeover, without warning
        text, _ = launcher.communicate(timeout=600)
    finally:
        _cleanup(out, launcher)
    assert launcher.returncode == 0, text[-4000:]
    assert "RESTART: op-a0" in text
    topics = read_topics(episode)
    events = topics[AUTHORITY_TOPIC]
    silent = [e for e in events if e["kind"] == "handback_approval" and "operator silent" in e["detail"]]
    assert silent, [e["kind"] + ":" + e["detail"] for e in events]  # the takeover ended by the timeline's rule
    steps = topics[STEP_TOPIC]
    held = [s for s in steps if s["authority"] == "hold"]
    assert held and all(max(map(abs, s["proposal"])) == 0.0 and not s["intervened"] for s in held)  # hold still
    # The release comes at the boundary before step k + 1 (event step k), which still holds;
    # the policy acts from the step after it.
    around = [s["authority"] for s in steps if s["step"] > silent[0]["step"]]
    assert around[:2] == ["hold", "policy"], around[:5]
    summary = json.loads((out / "summary.json").read_text())
    t = summary["transitions"]
    assert t["match"] and t["hold_steps"] >= len(held)  # hold steps never reached replay
    report = json.loads((out / "report" / "report.json").read_text())
    assert report["stages"]["A"]["pass"]  # replay holds exactly the recorded labels, no hold step among them
