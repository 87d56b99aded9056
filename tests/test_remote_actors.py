"""Actors that join a block from other hosts: the launcher's router, two actors started with
`hil actor --join` in a network namespace of their own (loopback when namespaces are not
available), and a peer without credentials refused at the transport."""

import json
import os
import shutil
import subprocess
import sys
import time

import pytest

from hil.budgets.card import DEFAULT_CARD
from hil.transport import free_ports

from conftest import demo_signed

ENV = {**os.environ, "PYTHONSAFEPATH": "1"}


def _netns():
    """A namespace joined to this one by a veth pair: (name, router address, None) — or None."""
    if os.geteuid() != 0 or shutil.which("ip") is None:
        return None
    tag = os.getpid() % 100000
    name, host, peer, net = f"hilt{tag}", f"vh{tag}", f"vn{tag}", 10 + tag % 200
    steps = [["ip", "netns", "add", name], ["ip", "link", "add", host, "type", "veth", "peer", "name", peer],
             ["ip", "link", "set", peer, "netns", name], ["ip", "addr", "add", f"10.213.{net}.1/30", "dev", host],
             ["ip", "link", "set", host, "up"],
             ["ip", "netns", "exec", name, "ip", "addr", "add", f"10.213.{net}.2/30", "dev", peer],
             ["ip", "netns", "exec", name, "ip", "link", "set", peer, "up"],
             ["ip", "netns", "exec", name, "ip", "link", "set", "lo", "up"]]
    for cmd in steps:
        if subprocess.run(cmd, capture_output=True).returncode != 0:
            subprocess.run(["ip", "netns", "del", name], capture_output=True)
            return None
    return name, f"10.213.{net}.1"


def _in(ns, argv):
    return (["ip", "netns", "exec", ns] if ns else []) + argv


def _small_card() -> str:
    return (DEFAULT_CARD.read_text().replace("eval_episodes = 200", "eval_episodes = 4")
            .replace("supervised_episodes = 40", "supervised_episodes = 2")
            .replace("competence_episodes = 50", "competence_episodes = 2")
            .replace("regression_episodes = 60", "regression_episodes = 1")
            .replace("shadow_episodes = 20", "shadow_episodes = 1").replace(
                'run = ["residual-zero", "calibration", "tuning", "dataset", "offline"]', "run = []"))


def _launch_remote_block(out, card, router: str, remote: int, steps: int, extra: list[str], **popen) -> subprocess.Popen:
    """`hil block run` of a block whose `remote` actors join through its router, a small learner."""
    sets = ["actor.mode=residual", "learner.warmup_transitions=100", "learner.utd=1", "learner.batch_size=64",
            "learner.hidden=[64, 64]", "block.actors=0", f"block.remote_actors={remote}",
            f"block.total_env_steps={steps}", f'block.router_listen="{router}"', *extra]
    return subprocess.Popen([sys.executable, "-m", "hil.app.cli", "block", "run", "--out", str(out), "--card",
                             str(card), *[x for s in sets for x in ("--set", s)]],
                            stderr=subprocess.STDOUT, env=ENV, **popen)


@pytest.mark.slow
def test_two_actors_join_through_the_router_and_an_anonymous_peer_is_refused(tmp_path):
    made = _netns()
    ns, address = made if made else (None, "127.0.0.1")
    router = f"tcp/{address}:{free_ports(1)[0]}"
    out = tmp_path / "block"
    card = tmp_path / "card.toml"
    card.write_text(_small_card())
    demo_signed(card)
    launcher = _launch_remote_block(out, card, router, 2, 800, ["block.select_checkpoints=2", "block.select_episodes=2"],
                                    stdout=subprocess.PIPE, text=True)
    remote = []
    try:
        deadline = time.monotonic() + 180
        while not (out / "join" / "r1.json").is_file():
            assert launcher.poll() is None and time.monotonic() < deadline, launcher.stdout.read()[-3000:]
            time.sleep(0.2)
        assert oct((out / "join" / "r0.json").stat().st_mode & 0o777) == "0o600"
        # A peer in the actors' namespace without credentials: refused when its link is set up.
        anonymous = subprocess.run(_in(ns, [sys.executable, "-c", (
            "from hil.config import TransportConfig; from hil.transport import ZenohTransport; "
            f"ZenohTransport(TransportConfig(mode='client', connect=('{router}',)))")]),
            capture_output=True, text=True, env=ENV, timeout=60)
        assert anonymous.returncode != 0 and "Unable to connect" in anonymous.stderr, anonymous.stderr[-2000:]
        for rid in ("r0", "r1"):  # each actor host holds only its own join file
            host = tmp_path / f"host-{rid}"
            host.mkdir()
            creds = host / "join.json"
            shutil.copy(out / "join" / f"{rid}.json", creds)
            os.chmod(creds, 0o600)
            remote.append(subprocess.Popen(_in(ns, [sys.executable, "-m", "hil.app.cli", "actor", "--join", router,
                                                    "--credentials", str(creds), "--out", str(host / "records")]),
                                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV,
                                           cwd=host))
        text, _ = launcher.communicate(timeout=600)
        outputs = [p.communicate(timeout=60)[0] for p in remote]
    finally:
        for p in [launcher, *remote]:
            if p.poll() is None:
                p.kill()
        if ns:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
    assert launcher.returncode == 0, text[-4000:]
    assert all(p.returncode == 0 for p in remote), outputs
    assert "remote actor r0 joined" in text and "remote actor r1 joined" in text
    summary = json.loads((out / "summary.json").read_text())
    t = summary["transitions"]
    assert t["match"] and t["received_deduplicated"] == t["mcap_steps"] == 800, t
    for rid in ("r0", "r1"):
        row = summary["actors"][rid]
        assert row["remote"] and row["records_verified"] and row["sent_transitions"] == 400
        assert row["mcap_steps"] == 400 and row["mcap_closed"] == row["mcap_episodes"]
        assert list((tmp_path / f"host-{rid}" / "records" / "episodes").glob("ep-*.mcap"))  # records on its host
    assert not list((out / "actors").glob("*/episodes"))  # none on the launcher's host
    assert summary["bus_refused"]["total"] == 0


@pytest.mark.slow
def test_a_remote_actor_stops_by_itself_when_its_launcher_is_killed(tmp_path):
    """No parent-death signal reaches an actor on another host: the launcher's roster is its
    heartbeat, and `transport.launcher_lost_s` after the last one the actor stops, in one line."""
    router = f"tcp/127.0.0.1:{free_ports(1)[0]}"
    out = tmp_path / "block"
    card = tmp_path / "card.toml"
    card.write_text(_small_card())
    demo_signed(card)
    launcher = _launch_remote_block(out, card, router, 1, 20000, ["transport.launcher_lost_s=4"],
                                    stdout=open(tmp_path / "launcher.log", "w"))
    host = tmp_path / "host"
    host.mkdir()
    actor = None
    try:
        deadline = time.monotonic() + 180
        while not (out / "join" / "r0.json").is_file():
            assert launcher.poll() is None and time.monotonic() < deadline, (tmp_path / "launcher.log").read_text()
            time.sleep(0.2)
        shutil.copy(out / "join" / "r0.json", host / "join.json")
        os.chmod(host / "join.json", 0o600)
        actor = subprocess.Popen([sys.executable, "-m", "hil.app.cli", "actor", "--join", router, "--credentials",
                                  str(host / "join.json"), "--out", str(host / "records")],
                                 stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV, cwd=host)
        while not list((host / "records" / "episodes").glob("ep-*.mcap")):  # it is running episodes
            assert actor.poll() is None and time.monotonic() < deadline, actor.stdout.read()[-3000:]
            time.sleep(0.2)
        time.sleep(1.0)
        launcher.kill()  # SIGKILL: nothing of the launcher says goodbye
        launcher.wait()
        killed = time.monotonic()
        text, _ = actor.communicate(timeout=60)
        stopped_after = time.monotonic() - killed
    finally:
        for p in (launcher, actor):
            if p is not None and p.poll() is None:
                p.kill()
    assert "no word from the block's launcher" in text, text[-3000:]
    assert 4.0 <= stopped_after < 20.0, (stopped_after, text[-2000:])
    assert actor.returncode == 3 and "NOT all persisted" in text  # its learner went with the launcher
    assert "Traceback" not in text, text[-3000:]


def test_the_roster_gives_up_an_actor_that_never_joins_or_falls_silent_and_keeps_one_that_finished(tmp_path):
    from dataclasses import replace

    from hil.app.remote_roster import RemoteRoster
    from hil.config import load_config

    cfg = load_config()
    cfg = replace(cfg, block=replace(cfg.block, remote_actors=3, join_timeout_s=60.0, remote_lost_s=20.0))
    now, lines = [0.0], []
    roster = RemoteRoster(cfg, tmp_path, lines.append, clock=lambda: now[0])
    assert roster.names == ["r0", "r1", "r2"]
    beats: dict[str, dict] = {}
    roster.heard("r0"), roster.heard("r1"), roster.heard("learner")
    now[0] = 15.0
    assert not roster.done(beats) and not roster.gone  # r2 may still join; r0 and r1 are live
    beats["r0"] = {"final": True, "steps": 100}
    roster.heard("r1")
    now[0] = 61.0  # r2 past the join timeout; r1 heard 46 s ago and r0 long ago, but r0 finished
    assert roster.done(beats)
    assert roster.gone == {"r1", "r2"}
    assert any("r2 did not join within 60 s" in s for s in lines) and any("r1 left" in s for s in lines)
    roster.write_statuses(beats)
    r0 = json.loads((tmp_path / "actors" / "r0" / "status.json").read_text())
    r1 = json.loads((tmp_path / "actors" / "r1" / "status.json").read_text())
    assert r0 == {"final": True, "steps": 100, "remote": True, "left": False} and r1["left"] is True
