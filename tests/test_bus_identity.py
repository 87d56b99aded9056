"""Identity from the key and no replay (issue 34), first on an in-process signed bus, then
over a real block's zenoh processes: a principal may not name another in its payload, and a
signed message captured once is not taken again — in the same run or in a resumed one."""

import queue
import time

import numpy as np

from hil.config import TransportConfig
from hil.events import StepCharge, StepCharges, encode_event
from hil.freshness import new_run_id
from hil.keys import Keys
from hil.messages import CheckpointMessage, Halt, OperatorMessage, TrainingFreeze, TransitionBatch
from hil.signing import block_principals, generate_block_keys
from hil.transport import Bus, open_transport


def _drain(q):
    out = []
    while not q.empty():
        out.append(q.get_nowait())
    return out


def _batch(actor: str, n: int = 4) -> bytes:
    z = np.zeros((n, 3), np.float32)
    return TransitionBatch(actor, 1, 0, z, z, np.zeros((n, 2), np.float32), np.full(n, 50.0, np.float32),
                           np.zeros(n, np.uint8), np.zeros(n, np.uint8), np.ones(n, np.uint8), np.zeros(n, np.uint8),
                           np.full(n, 10, np.int64), np.arange(n, dtype=np.int64)).to_bytes()


def _charges(actor: str) -> bytes:
    return encode_event(StepCharges(actor, (StepCharge(actor, 1, 1, 1, 0.1, 0.0, False, False, False),)))


def test_a_principal_cannot_name_another_in_its_payload(tmp_path):
    keyring = generate_block_keys(tmp_path / "keys", block_principals(["a0", "a1"]))
    cfg = TransportConfig(block="b1", keyring=str(keyring))
    bus = Bus()
    learner, keeper = open_transport(cfg, bus, principal="learner"), open_transport(cfg, bus, principal="keeper")
    a1, op1 = open_transport(cfg, bus, principal="actor:a1"), open_transport(cfg, bus, principal="operator:a1")
    k = Keys("b1")
    got_t, got_f, got_e, got_o = queue.Queue(), queue.Queue(), queue.Queue(), queue.Queue()
    learner.subscribe(k.all_transitions, got_t)
    learner.subscribe(k.freeze, got_f)
    keeper.subscribe(k.all_events, got_e)
    a1.subscribe(k.operator("a1"), got_o)
    # a1's own key, its own signature, a payload that names a0:
    a1.publish(k.transitions("a1"), _batch("a0"))
    a1.publish(k.freeze, TrainingFreeze("a0", 1, True, "ambiguity").to_bytes())
    a1.publish(k.events("a1"), _charges("a0"))
    op1.publish(k.operator("a1"), OperatorMessage("op-a0", 1, time.time(), "supervisor", "takeover").to_bytes())
    # and what it may say of itself:
    a1.publish(k.transitions("a1"), _batch("a1"))
    a1.publish(k.freeze, TrainingFreeze("a1", 2, True, "ambiguity").to_bytes())
    a1.publish(k.events("a1"), _charges("a1"))
    op1.publish(k.operator("a1"), OperatorMessage("op-a1", 2, time.time(), "supervisor", "takeover").to_bytes())
    assert [TransitionBatch.from_bytes(p, 3, 2).actor for _, p in _drain(got_t)] == ["a1"]
    assert [TrainingFreeze.from_bytes(p).actor for _, p in _drain(got_f)] == ["a1"]
    assert len(_drain(got_e)) == 1 and len(_drain(got_o)) == 1
    assert learner.counts() == {"transitions:identity_mismatch": 1, "freeze:identity_mismatch": 1}
    assert keeper.counts() == {"events:identity_mismatch": 1}
    assert a1.counts() == {"operator:identity_mismatch": 1}
    # A halt names its sender too: the keeper's key signing "by launcher" is refused.
    got_h = queue.Queue()
    a1.subscribe(k.halt, got_h)
    keeper.publish(k.halt, Halt("launcher", "complete").to_bytes())
    keeper.publish(k.halt, Halt("keeper", "meter reached").to_bytes())
    assert [Halt.from_bytes(p).by for _, p in _drain(got_h)] == ["keeper"]
    assert a1.counts()["halt:identity_mismatch"] == 1


def test_a_captured_message_is_not_taken_again_nor_in_another_run(tmp_path):
    keyring = generate_block_keys(tmp_path / "keys", block_principals(["a0"]))
    run1, run2 = new_run_id(), new_run_id()
    bus = Bus()
    k = Keys("b1")
    cfg1 = TransportConfig(block="b1", keyring=str(keyring), run=run1)
    launcher = open_transport(cfg1, bus, principal="launcher")  # announces the roster
    learner, actor = open_transport(cfg1, bus, principal="learner"), open_transport(cfg1, bus, principal="actor:a0")
    wire = bus.transport()  # an eavesdropper on the wire: it keeps the signed bytes
    captured = queue.Queue()
    wire.subscribe(k.checkpoints, captured)
    wire.subscribe(k.halt, captured)
    got = queue.Queue()
    actor.subscribe(k.checkpoints, got)
    actor.subscribe(k.halt, got)
    deadline = time.monotonic() + 5
    while actor._holding and time.monotonic() < deadline:  # the first roster releases the actor's inbox
        time.sleep(0.05)
    assert not actor._holding
    learner.publish(k.checkpoints, CheckpointMessage(1, {}, {}).to_bytes())
    launcher.publish(k.halt, Halt("launcher", "complete").to_bytes())
    assert len(_drain(got)) == 2
    old = _drain(captured)
    for key, data in old:  # the same run: not newer than what was taken
        wire.publish(key, data)
    assert _drain(got) == [] and actor.counts() == {"checkpoints:replayed": 1, "halt:replayed": 1}

    # A process started later in the same run learns the counters from the roster before it takes anything.
    launcher.subscribe(k.all_health, queue.Queue())
    learner.publish(k.health("learner"), b"the learner's heartbeat: the launcher's floor for it")
    time.sleep(1.6)  # the roster's floors are those of a second ago
    late = open_transport(cfg1, bus, principal="actor:a0")
    got_late = queue.Queue()
    late.subscribe(k.checkpoints, got_late)
    wire.publish(*old[0])  # before the roster: held, then refused by the floor
    deadline = time.monotonic() + 5
    while late._holding and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _drain(got_late) == [] and late.counts() == {"checkpoints:replayed": 1}

    # A resumed block is a new run: nothing of the first is taken, though the keys are the same.
    cfg2 = TransportConfig(block="b1", keyring=str(keyring), run=run2)
    bus2 = Bus()
    launcher2 = open_transport(cfg2, bus2, principal="launcher")
    learner2, actor2 = open_transport(cfg2, bus2, principal="learner"), open_transport(cfg2, bus2, principal="actor:a0")
    got2 = queue.Queue()
    actor2.subscribe(k.checkpoints, got2)
    actor2.subscribe(k.halt, got2)
    for key, data in old:
        bus2.transport().publish(key, data)
    learner2.publish(k.checkpoints, CheckpointMessage(1, {}, {}).to_bytes())
    deadline = time.monotonic() + 5
    while got2.qsize() < 1 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert len(_drain(got2)) == 1 and actor2.counts() == {"checkpoints:replayed": 1, "halt:replayed": 1}
    for t in (launcher, learner, actor, late, launcher2, learner2, actor2):  # their threads stop with them
        t.close()


def test_a_restarted_senders_predecessor_is_refused_after_it(tmp_path):
    keyring = generate_block_keys(tmp_path / "keys", block_principals(["a0"]))
    cfg = TransportConfig(block="b1", keyring=str(keyring))
    bus = Bus()
    k = Keys("b1")
    actor = open_transport(cfg, bus, principal="actor:a0")
    got = queue.Queue()
    actor.subscribe(k.checkpoints, got)
    first = open_transport(cfg, bus, principal="learner")
    held = first.signer.sign(k.checkpoints, CheckpointMessage(5, {}, {}).to_bytes())  # signed, never sent yet
    time.sleep(0.002)
    second = open_transport(cfg, bus, principal="learner")  # the learner restarted
    second.publish(k.checkpoints, CheckpointMessage(6, {}, {}).to_bytes())
    bus.transport().publish(k.checkpoints, held)  # the predecessor's message, delivered after its successor's
    assert [CheckpointMessage.from_bytes(p).version for _, p in _drain(got)] == [6]
    assert actor.counts() == {"checkpoints:replayed": 1}


def _launch(args: list[str]):
    import os
    import subprocess
    import sys

    return subprocess.Popen([sys.executable, "-m", "hil.app.cli", "block", "run", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env={**os.environ, "PYTHONSAFEPATH": "1"})


def _run_id(out, launcher, timeout: float = 240.0, other_than: str = "") -> str:
    import json

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            run = json.loads((out / "launcher-status.json").read_text()).get("run", "")
        except (OSError, ValueError):
            run = ""
        if run and run != other_than and len(list(out.glob("actors/a0/episodes/ep-*.mcap"))) >= 2:
            return run
        assert launcher.poll() is None, launcher.stdout.read()[-3000:]
        time.sleep(0.2)
    raise AssertionError("the block did not start")


class _Wire:
    """An eavesdropper that keeps the signed bytes it hears (with actor a0's zenoh password), and
    sends them again with the zenoh password of each one's sender (stolen; no signing key)."""

    def __init__(self, cfg, keys: Keys) -> None:
        from dataclasses import replace

        from hil.transport import ZenohTransport

        self.cfg, self.keys = replace(cfg, run=""), keys
        self.session = ZenohTransport(self.cfg, principal="actor:a0")
        self.heard: queue.Queue = queue.Queue()
        self.session.subscribe(keys.checkpoints, self.heard)
        self.session.subscribe(keys.operator("a0"), self.heard)

    def capture(self, timeout: float = 60.0) -> list[tuple[str, bytes]]:
        """At least one checkpoint and one operator message."""
        got: list[tuple[str, bytes]] = []
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            got += _drain(self.heard)
            kinds = {key.split("/")[2] for key, _ in got}
            if {"checkpoints", "operator"} <= kinds:
                return got
            time.sleep(0.1)
        raise AssertionError(f"heard only {sorted({k for k, _ in got})}")

    def replay(self, messages: list[tuple[str, bytes]]) -> None:
        from hil.transport import ZenohTransport

        senders = {"checkpoints": "learner", "operator": "operator:a0", "halt": "launcher"}
        sessions = {who: ZenohTransport(self.cfg, principal=who) for who in senders.values()}
        try:
            time.sleep(1.0)  # routes form
            for key, data in messages:
                sessions[senders[key.split("/")[2]]].publish(key, data)
            time.sleep(0.5)
        finally:
            for session in sessions.values():
                session.close()

    def close(self) -> None:
        self.session.close()


def _capture_a_first_run(tmp_path, out):
    """Run a block, capture its bus and a signed halt of it, and stop it mid-training (SIGTERM).
    Returns the run's transport config as a client, its keys, the capture and the halt."""
    import json
    import signal
    from dataclasses import replace

    from hil.config import load_config
    from hil.signing import load_signer

    from test_recovery import SETS, _card, _cleanup

    sets = SETS + ["block.total_env_steps=2000", "operator.mode=scripted"]
    launcher = _launch(["--out", str(out), "--card", str(_card(tmp_path)), *[x for s in sets for x in ("--set", s)]])
    try:
        run1 = _run_id(out, launcher)
        cfg = load_config(out / "config.toml")
        keys = Keys(cfg.transport.block)
        router = json.loads((out / "endpoints.json").read_text())["router"]
        client = replace(cfg.transport, mode="client", listen=(), connect=(router,))
        wire = _Wire(client, keys)
        first_run = wire.capture()
        wire.close()
        # A halt of run 1 with the launcher's signature, as a capture of it would hold.
        halt1 = (keys.halt, load_signer(cfg.transport.keyring, "launcher", bytes.fromhex(run1))
                 .sign(keys.halt, Halt("launcher", "complete").to_bytes()))
        launcher.send_signal(signal.SIGTERM)  # stopped mid-training
        launcher.communicate(timeout=120)
    finally:
        _cleanup(out, launcher)
    return run1, client, keys, [*first_run, halt1]


def _attack_the_resumed_run(out, run1, client, keys, old_messages):
    """Resume the block; replay the old run's messages and the new run's own into it; publish as
    a1 under a0's name; listen as a1. Returns (console text, return code, attack time, keys a1 heard)."""
    import json
    from dataclasses import replace

    from hil.transport import ZenohTransport

    from test_recovery import _cleanup, _pid

    resumed = _launch(["--resume", str(out)])
    try:
        run2 = _run_id(out, resumed, other_than=run1)
        before = len(list(out.glob("actors/a0/episodes/ep-*.mcap")))
        deadline = time.monotonic() + 240  # a0 of this run is up (it has begun an episode of its own)
        while len(list(out.glob("actors/a0/episodes/ep-*.mcap"))) == before:
            assert time.monotonic() < deadline and resumed.poll() is None, "a0 did not start in the resumed run"
            time.sleep(0.2)
        router = json.loads((out / "endpoints.json").read_text())["router"]  # a new port in the new run
        client = replace(client, connect=(router,))
        wire = _Wire(client, keys)
        wire.replay(old_messages)  # into the resumed run
        wire.replay(wire.capture())  # and this run's own, heard and sent again
        # a1's own credentials (what its join file holds), naming a0:
        a1 = open_transport(replace(client, run=run2), principal="actor:a1")
        listener = ZenohTransport(replace(client, run=""), principal="actor:a1")  # and reading everything
        heard_by_a1: queue.Queue = queue.Queue()
        listener.subscribe(f"hil/{keys.block}/**", heard_by_a1)
        time.sleep(1.0)
        a1.publish(keys.transitions("a1"), _batch("a0"))
        a1.publish(keys.freeze, TrainingFreeze("a0", 10**6, True, "ambiguity").to_bytes())
        a1.publish(keys.events("a1"), _charges("a0"))
        time.sleep(2.0)
        a1.close()
        listener.close()
        wire.close()
        attacked = time.time()
        assert _pid(out, "hil.actors", "a0"), "a0 ended before the attack"
        text, _ = resumed.communicate(timeout=600)
    finally:
        _cleanup(out, resumed)
    return text, resumed.returncode, attacked, {key for key, _ in _drain(heard_by_a1)}


@__import__("pytest").mark.slow
def test_a_real_block_refuses_another_actors_name_and_replays_in_the_same_and_a_resumed_run(tmp_path):
    import json

    from hil.transport import key_matches

    out = tmp_path / "block"
    run1, client, keys, old_messages = _capture_a_first_run(tmp_path, out)
    text, rc, attacked, heard = _attack_the_resumed_run(out, run1, client, keys, old_messages)
    assert rc == 0, text[-4000:]
    assert (out / "actors" / "a0" / "status.json").stat().st_mtime > attacked  # a0's counters written after it
    summary = json.loads((out / "summary.json").read_text())
    t = summary["transitions"]
    assert t["match"] and t["received_deduplicated"] == t["mcap_steps"] == 2000, t  # at its planned steps
    refused = summary["bus_refused"]["by_process"]
    assert refused["a0"].get("checkpoints:replayed", 0) >= 2 and refused["a0"].get("operator:replayed", 0) >= 2
    assert refused["a0"].get("halt:replayed", 0) == 1
    # and nothing genuine was refused: a1 saw only the replayed checkpoints and halt
    assert set(refused["a0"]) <= {"checkpoints:replayed", "operator:replayed", "halt:replayed"}, refused
    assert set(refused["a1"]) <= {"checkpoints:replayed", "halt:replayed"}, refused
    assert refused["learner"].get("transitions:identity_mismatch") == 1
    assert refused["learner"].get("freeze:identity_mismatch") == 1
    assert refused["keeper"].get("events:identity_mismatch") == 1
    report = json.loads((out / "report" / "report.json").read_text())
    assert report["halt_reason"].startswith("complete")
    # The router forwards to a1's user only what an actor host reads: nothing of a0's.
    readable = keys.read_by("actor:a1")
    assert heard and all(any(key_matches(expr, key) for expr in readable) for key in heard), heard
    assert not any("/a0" in key or "/transitions/" in key or "/events/" in key for key in heard), heard
