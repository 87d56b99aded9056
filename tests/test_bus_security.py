"""A block's bus refuses what its own principals did not sign (issue 19): the signing layer on
an in-process bus, then a real `hil block run` attacked over zenoh with the project's own
encoders — by a client without credentials (refused by the launcher's router), and by one
holding a stolen zenoh password but no signing key (the router's ACL drops what that user may
not put, the signature check refuses and counts the rest)."""

import json
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from hil.config import TransportConfig, load_config
from hil.events import AuthorityEvent, encode_event
from hil.keys import Keys
from hil.messages import CheckpointMessage, Halt, OperatorMessage, TransitionBatch
from hil.policy import PolicyNet, policy_dims
from hil.signing import block_principals, generate_block_keys, load_signer
from hil.transport import Bus, ZenohTransport, open_transport

from conftest import demo_signed

ENV = {**os.environ, "PYTHONSAFEPATH": "1"}


def _drain(q):
    out = []
    while not q.empty():
        out.append(q.get_nowait())
    return out


def test_signed_bus_delivers_only_what_the_key_allows_and_counts_the_rest(tmp_path):
    import queue

    keys = generate_block_keys(tmp_path / "keys", block_principals(["a0", "a1"]))
    assert oct(os.stat(keys).st_mode & 0o777) == "0o700"
    assert all(oct(os.stat(f).st_mode & 0o777) == "0o600" for f in keys.glob("*.key"))
    cfg = TransportConfig(block="b1", keyring=str(keys))
    bus = Bus()
    learner = open_transport(cfg, bus, principal="learner")
    actor0, actor1 = open_transport(cfg, bus, principal="actor:a0"), open_transport(cfg, bus, principal="actor:a1")
    op, safety = open_transport(cfg, bus, principal="operator:a0"), open_transport(cfg, bus, principal="safety:a0")
    raw = bus.transport()  # a peer with no key
    k = Keys("b1")
    got_t, got_c, got_o = queue.Queue(), queue.Queue(), queue.Queue()
    learner.subscribe(k.all_transitions, got_t)
    actor0.subscribe(k.checkpoints, got_c)
    actor0.subscribe(k.operator("a0"), got_o)
    actor0.publish(k.transitions("a0"), b"mine")
    actor1.publish(k.transitions("a0"), b"a1 posing as a0")  # a real principal, the wrong key
    raw.publish(k.transitions("a0"), b"unsigned")
    learner.publish(k.checkpoints, b"v2")
    actor1.publish(k.checkpoints, b"an actor's checkpoint")
    clear = OperatorMessage("op-a0", 1, time.time(), "safety_operator", "estop_clear").to_bytes()
    op.publish(k.operator("a0"), clear)  # the supervisor's credential cannot clear an E-stop
    safety.publish(k.operator("a0"), clear)  # the safety operator's can
    tampered = bytearray(actor0.signer.sign(k.transitions("a0"), b"mine"))
    tampered[-1] ^= 1
    raw.publish(k.transitions("a0"), bytes(tampered))
    assert [p for _, p in _drain(got_t)] == [b"mine"]
    assert [p for _, p in _drain(got_c)] == [b"v2"]
    assert [p for _, p in _drain(got_o)] == [clear]
    assert learner.counts() == {"transitions:not_authorized": 1, "transitions:unsigned": 1,
                                "transitions:bad_signature": 1}
    assert actor0.counts() == {"checkpoints:not_authorized": 1, "operator:not_authorized": 1}
    with pytest.raises(FileExistsError):  # keys are never overwritten
        generate_block_keys(tmp_path / "keys", ["learner"])
    with pytest.raises(ValueError, match="no usable key"):
        load_signer(keys, "mallory")


def _forgeries(block: str, obs_dim: int, act_dim: int) -> list[tuple[str, bytes]]:
    k = Keys(block)
    net = PolicyNet(obs_dim, act_dim, (64, 64))
    n = 100
    batch = TransitionBatch("a0", 1, 0, np.zeros((n, obs_dim), np.float32), np.zeros((n, obs_dim), np.float32),
                            np.zeros((n, act_dim), np.float32), np.full(n, 50.0, np.float32), np.zeros(n, np.uint8),
                            np.zeros(n, np.uint8), np.ones(n, np.uint8), np.zeros(n, np.uint8),
                            np.full(n, 999, np.int64), np.arange(n, dtype=np.int64))
    now = time.time()
    out = [(k.checkpoints, CheckpointMessage(1_000_000, net.architecture(), net.weights()).to_bytes()),
           (k.operator("a0"), OperatorMessage("mallory", 1, now, "supervisor", "takeover").to_bytes()),
           (k.operator("a0"), OperatorMessage("mallory2", 1, now, "safety_operator", "estop_clear").to_bytes()),
           (k.transitions("a0"), batch.to_bytes()),
           (k.halt, Halt("keeper", "mallory says stop").to_bytes()), (k.halt, b"garbage")]
    out += [(k.events("a0"), encode_event(AuthorityEvent("a0", 1, i, "controller_acceptance", "supervisor", "mallory",
                                                           i, now, now, 0.0))) for i in range(50)]
    return out


@pytest.mark.slow
def test_a_peer_outside_the_block_cannot_steer_it(tmp_path: Path):
    from hil.budgets.card import DEFAULT_CARD

    out = tmp_path / "block"
    card = tmp_path / "card.toml"
    card.write_text(DEFAULT_CARD.read_text().replace("eval_episodes = 200", "eval_episodes = 4")
                    .replace("supervised_episodes = 40", "supervised_episodes = 2")
                    .replace("competence_episodes = 50", "competence_episodes = 2")
                    .replace("regression_episodes = 60", "regression_episodes = 1")
                    .replace("shadow_episodes = 20", "shadow_episodes = 1").replace(
                        'run = ["residual-zero", "calibration", "tuning", "dataset", "offline"]', "run = []"))
    demo_signed(card)
    sets = ["actor.mode=residual", "learner.warmup_transitions=100", "learner.utd=1", "learner.batch_size=64",
            "learner.hidden=[64, 64]", "block.actors=1", "block.total_env_steps=2500", "operator.mode=scripted"]
    block = subprocess.Popen([sys.executable, "-m", "hil.app.cli", "block", "run", "--out", str(out), "--card", str(card),
                              *[x for s in sets for x in ("--set", s)]], stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True, env=ENV)
    try:
        deadline = time.monotonic() + 120
        while not ((out / "endpoints.json").is_file() and (out / "actors" / "a0" / "episodes").is_dir()):
            assert time.monotonic() < deadline and block.poll() is None, "the block did not start"
            time.sleep(0.2)
        cfg = load_config(out / "config.toml")
        router = json.loads((out / "endpoints.json").read_text())["router"]
        anonymous = TransportConfig(mode="client", connect=(router,))
        with pytest.raises(Exception, match="Unable to connect"):  # no credentials: refused at the transport
            ZenohTransport(anonymous)
        # A stolen password (actor a0's zenoh user) without a0's signing key:
        stolen = replace(anonymous, block=cfg.transport.block, keyring=cfg.transport.keyring)
        mallory = ZenohTransport(stolen, principal="actor:a0")
        try:
            time.sleep(1.0)
            obs_dim, act_dim = policy_dims(cfg.actor.mode)
            for key, payload in _forgeries(cfg.transport.block, obs_dim, act_dim):
                mallory.publish(key, payload)
            time.sleep(1.0)
        finally:
            mallory.close()
        stdout, _ = block.communicate(timeout=600)
    finally:
        if block.poll() is None:
            block.kill()
    assert block.returncode == 0, stdout[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["transitions"]["match"] and summary["transitions"]["received_deduplicated"] == 2500
    a0 = summary["actors"]["a0"]
    assert max(a0["swapped_versions"]) <= summary["learner"]["final_version"] < 1_000_000  # no forged policy ran
    from hil.records import AUTHORITY_TOPIC, read_topics

    senders = {e["sender"] for f in (out / "actors" / "a0" / "episodes").glob("*.mcap")
               for e in read_topics(f).get(AUTHORITY_TOPIC, [])}
    assert "op-a0" in senders and not senders & {"mallory", "mallory2"}  # nobody else ever held authority
    refused = summary["bus_refused"]["by_process"]
    # What a0's user may put passes the router's ACL and dies at the signature check, counted ...
    assert refused["learner"].get("transitions:unsigned", 0) >= 1 and refused["keeper"].get("events:unsigned", 0) == 50
    # ... what it may not (checkpoints, another's operator key, halts) never reaches anyone.
    assert not any(k.split(":")[0] in ("checkpoints", "operator", "halt") for c in refused.values() for k in c)
    report = json.loads((out / "report" / "report.json").read_text())
    assert report["halt_reason"].startswith("complete") and "mallory" not in json.dumps(report["halt_reason"])
    keeper = json.loads((out / "keeper" / "status.json").read_text())
    assert keeper["halt"] is None or "mallory" not in json.dumps(keeper["halt"])
    assert f"bus: {summary['bus_refused']['total']} messages refused" in stdout


def test_an_episode_file_survives_sigkill_up_to_its_last_second(tmp_path):
    """A writer killed mid-episode: the file is readable and holds all but about the last second."""
    script = f"""
import sys, time
from hil.records import EpisodeWriter, StepRecord
w = EpisodeWriter(__import__("pathlib").Path({str(tmp_path / "ep-000001.mcap")!r}), flush_every_s=0.5)
for i in range(100000):
    w.write_step(StepRecord("a0", 1, i, i * 0.1, [0.0] * 25, [0.0] * 25, [], [], [], [], [], [], [], "insert", False,
                            "policy", 0.0, {{}}, False, False, False, "", 0.0, 0))
    print(i, flush=True)
    time.sleep(0.002)
"""
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, env=ENV)
    lines = []
    deadline = time.monotonic() + 60
    while len(lines) < 600 and time.monotonic() < deadline:
        lines.append(proc.stdout.readline())
    proc.kill()  # SIGKILL: no close, no index, no summary
    proc.wait()
    from hil.records import STEP_TOPIC, read_topics

    written = int(lines[-1])
    kept = read_topics(tmp_path / "ep-000001.mcap").get(STEP_TOPIC, [])
    assert [s["step"] for s in kept] == list(range(len(kept)))  # a prefix, in order
    assert written - len(kept) < 400 and len(kept) > 100  # at most ~0.5 s (+ the kill's lag) of steps lost
    # The stock MCAP stream reader (not hil's) gets every one of those steps, then meets the cut.
    from mcap.exceptions import EndOfFile
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    topics, steps = {}, 0
    with open(tmp_path / "ep-000001.mcap", "rb") as f, pytest.raises(EndOfFile):
        for record in StreamReader(f).records:
            if isinstance(record, Channel):
                topics[record.id] = record.topic
            elif isinstance(record, Message):
                steps += topics[record.channel_id] == STEP_TOPIC
    assert steps == len(kept)
    from hil.records import EpisodeWriter

    with pytest.raises(FileExistsError):  # a record is never overwritten
        EpisodeWriter(tmp_path / "ep-000001.mcap")


@pytest.mark.slow  # a real block's processes (the fast tier stays under 3 minutes)
def test_a_restarted_actor_goes_on_after_its_last_record_and_nothing_is_lost(tmp_path):
    from inproc import run_in_process_block

    cfg = load_config(overrides=["cell.slice=nominal", "actor.mode=residual", "learner.warmup_transitions=50",
                                 "learner.hidden=[32, 32]", "learner.batch_size=32", "learner.utd=1"])
    out = tmp_path / "a0"
    learner, statuses = run_in_process_block(cfg, tmp_path, [("a0", out, 150, 1), ("a0", out, 300, 2)])
    files = sorted((out / "episodes").glob("ep-*.mcap"))
    numbers = [int(f.stem.split("-")[1]) for f in files]
    assert numbers == list(range(1, len(files) + 1))  # the second incarnation numbered on
    from hil.records import count_mcap_steps

    steps, episodes, closed = count_mcap_steps(out / "episodes")
    assert steps == 300 and learner["received"] == 300 and learner["duplicates"] == 0
    first, second = statuses  # the second carried on from the first: its quota, numbers and counters
    assert first["sent_transitions"] == 150 and second["sent_transitions"] == 300 and second["incarnations"] == 2
    assert second["episodes"] == episodes and len(second["episode_success"]) == episodes
    assert second["sent_batches"] > first["sent_batches"] and second["steps"] == 300
