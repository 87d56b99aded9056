"""Operator protocol, authority gate, scripted supervisor and stub-driven teleop (real pygame
events under SDL's dummy driver), through the actor loop, MCAP and the learner's replay."""

import json
from pathlib import Path

import numpy as np
import pytest
import safetensors.numpy as stnp

from hil.actors.authority import AuthorityGate
from hil.codec import CodecError
from hil.config import OperatorConfig, load_config
from hil.messages import ActorState, OperatorMessage
from hil.records import AUTHORITY_TOPIC, STEP_TOPIC, read_topics
from inproc import run_in_process_block


class FakeClock:
    def __init__(self, t=1000.0):
        self.t = t

    def __call__(self):
        return self.t


def _gate():
    clock = FakeClock()
    return AuthorityGate("a0", OperatorConfig(deadline_s=0.25), clock=clock), clock


def _send(gate, *msgs):
    for m in msgs:
        gate.inbox.put(("k", m.to_bytes()))
    gate.poll()


def _m(seq, kind, role="supervisor", stamp=1000.0, sender="op", **kw):
    return OperatorMessage(sender, seq, stamp, role, kind, **kw)


def test_estop_has_priority_latches_and_only_the_safety_role_clears_it():
    gate, clock = _gate()
    _send(gate, _m(1, "takeover"))
    assert gate.holder == "operator"
    _send(gate, _m(2, "action", action=(0.1, 0, 0, 0)), _m(3, "estop", role="supervisor"))
    assert gate.command() == ("estop", None)  # E-stop wins over the operator's action in the same poll
    assert gate.holder == "policy"  # and revokes the takeover
    _send(gate, _m(4, "estop_clear", role="supervisor"))  # wrong role
    _send(gate, _m(5, "estop_clear", role="intervention_actor"))
    assert gate.command()[0] == "estop" and gate.counts["rejected_role"] == 2
    _send(gate, _m(6, "takeover"))  # no takeover under a latched E-stop
    assert gate.command()[0] == "estop" and gate.counts["rejected_estopped"] == 1
    _send(gate, _m(7, "estop_clear", role="safety_operator"))
    assert gate.command() == ("policy", None)
    kinds = [r.kind for r in gate.drain_records() if hasattr(r, "kind")]
    assert kinds.index("estop") < kinds.index("estop_clear")


def test_stale_reordered_and_unauthorised_messages_are_rejected():
    gate, clock = _gate()
    _send(gate, _m(1, "takeover", stamp=clock.t - 1.0))  # 1 s old > 0.25 s deadline
    assert gate.holder == "policy" and gate.counts["rejected_stale"] == 1
    _send(gate, _m(5, "takeover"), _m(4, "handback"))  # seq 4 after 5: out of order
    assert gate.holder == "operator" and gate.counts["rejected_out_of_order"] == 1
    _send(gate, _m(6, "action", sender="other", action=(0, 0, 0, 0)))  # not the holder
    assert gate.counts["rejected_no_authority"] == 1
    _send(gate, _m(7, "action", action=(0.2, 0, 0, 0)))
    kind, action = gate.command()
    assert kind == "operator" and np.allclose(action, (0.2, 0, 0, 0))
    clock.t += 1.0  # the operator's last action goes stale: hold, never the policy
    assert gate.command() == ("hold", None)  # no fresh command: the cell holds, nobody's action


def test_operator_messages_are_validated_on_decode():
    good = _m(1, "action", action=(0.0, 0.0, 0.0, 0.0))
    assert OperatorMessage.from_bytes(good.to_bytes()) == good
    for bad in (_m(1, "dance"), _m(1, "action", role="robot", action=(0, 0, 0, 0)),
                _m(1, "action", action=(float("nan"), 0, 0, 0)), _m(1, "label", label="maybe")):
        with pytest.raises(CodecError):
            OperatorMessage.from_bytes(bad.to_bytes())
    with pytest.raises(CodecError):
        OperatorMessage.from_bytes(b"\x00" * 40)
    st = ActorState("a0", 1, 3, "insert", "policy", False, 2.0, 0.0, np.zeros(25, np.float32),
                    np.ones(25, np.float32), {"front": np.zeros((64, 64, 3), np.uint8)})
    back = ActorState.from_bytes(st.to_bytes())
    assert back.images["front"].shape == (64, 64, 3) and np.all(back.true_state == 1)


def test_the_supervisor_view_fields_are_checked_on_decode():
    from dataclasses import replace

    assert OperatorMessage.from_bytes(_m(1, "watch", view=224).to_bytes()).view == 224
    for px in (-1, 257, 100_000):  # the cell's offscreen buffer is 256 px
        with pytest.raises(CodecError):
            OperatorMessage.from_bytes(_m(1, "watch", view=px).to_bytes())
    st = ActorState("a0", 1, 3, "insert", "operator", False, 2.0, 0.0, np.zeros(25, np.float32),
                    np.zeros(25, np.float32), {"front": np.zeros((32, 32, 3), np.uint8)},
                    proposal=(0.1, 0.2, 0.3, 0.4), sent=(0.0, 0.0, 0.0, 0.0), force_limit_n=60.0,
                    marks={"front": {"estimate": (10.0, 12.5)}})
    back = ActorState.from_bytes(st.to_bytes())
    assert back.proposal == st.proposal and back.marks == st.marks and back.force_limit_n == 60.0
    for bad in (replace(st, proposal=(0.1, 0.2)), replace(st, sent=(float("nan"),) * 4),
                replace(st, marks={"wrist": {"estimate": (1.0, 1.0)}}),  # a camera the state does not carry
                replace(st, marks={"front": {"estimate": (float("inf"), 1.0)}}), replace(st, force_limit_n=float("nan"))):
        with pytest.raises(CodecError):
            ActorState.from_bytes(bad.to_bytes())


def _stub_cfg(script: Path, *extra):
    return load_config(overrides=[
        "cell.slice=nominal", "actor.mode=residual", "learner.warmup_transitions=50", "learner.utd=1",
        "learner.batch_size=32", "learner.hidden=[32, 32]", "operator.mode=stub", f"operator.script={script}",
        *extra])


def _episode_topics(folder: Path, n: int = 1):
    return read_topics(sorted(folder.glob("*.mcap"))[n - 1])


@pytest.mark.slow
def test_stub_takeover_and_handback_give_exact_boundaries_in_mcap_and_replay(tmp_path: Path):
    script = tmp_path / "s.jsonl"
    lines = [{"step": 5, "key": "t"}, {"step": 5, "key": "up", "action": "down"},
             {"step": 15, "key": "up", "action": "up"}, {"step": 15, "key": "h"}]
    script.write_text("\n".join(json.dumps(x) for x in lines))
    cfg = _stub_cfg(script)
    counters, statuses = run_in_process_block(cfg, tmp_path, [("a0", tmp_path / "a0", 60, 0)])
    topics = _episode_topics(tmp_path / "a0" / "episodes")
    steps = topics[STEP_TOPIC]
    intervened = [s["step"] for s in steps if s["intervened"]]
    assert intervened == list(range(6, 16))  # state 5 answered → steps 6..15; handback at 15 → 16 is the policy's
    for s in steps:
        if s["intervened"]:  # the operator's command, not the policy's, went to Π_C
            assert s["authority"] == "operator" and s["proposal"] == [0.0, 0.5, 0.0, 0.0]
        else:
            assert s["authority"] == "policy"
    kinds = [e["kind"] for e in topics[AUTHORITY_TOPIC]]
    assert kinds == ["intervention_request", "controller_acceptance", "policy_queue_purge", "human_recovery",
                     "handback_request", "handback_approval"]
    assert statuses[0]["human_charges"]["intervention_actor"] == pytest.approx(10 * 0.1 + 3.0)
    # the learner's persisted replay flags exactly those steps, and put them in the demo buffer too
    segs = [stnp.load_file(str(p)) for p in sorted((tmp_path / "learner" / "replay").glob("seg-*.safetensors"))]
    flagged = sorted(int(s) for seg in segs for s, e, i in zip(seg["step"], seg["episode"], seg["intervened"])
                     if i and e == 1)
    assert flagged == list(range(6, 16))
    assert counters["intervened"] == 10 and counters["demo_size"] >= 10
    op = run_in_process_block.operators[0]
    assert op["joystick"] == "no joystick connected: keyboard only"  # teleop runs without a joystick
    # the stub's window asked for the cameras: the actor rendered them for (nearly) every state
    assert statuses[0]["supervisor_view"]["frames"] >= 50 and statuses[0]["supervisor_view"]["render_s"] > 0


@pytest.mark.slow
def test_estop_in_one_step_and_stub_rejections_are_deterministic(tmp_path: Path):
    script = tmp_path / "s.jsonl"
    lines = [{"step": 2, "key": "t", "stamp_shift_s": -5.0},  # stale: rejected
             {"step": 3, "key": "t"}, {"step": 4, "key": "h", "seq_shift": -3},  # out of order: rejected
             {"step": 8, "key": "space"},  # E-stop: step 9 is held and the episode ends
             {"step": -1, "episode": 2, "key": "c"}]  # the safety role clears it before episode 2
    script.write_text("\n".join(json.dumps(x) for x in lines))
    cfg = _stub_cfg(script, "operator.safety_credential=true")  # this window may clear the E-stop
    runs = []
    for k in range(2):
        out = tmp_path / f"run{k}"
        _, statuses = run_in_process_block(cfg, out, [("a0", out / "a0", 40, 0)])
        topics = _episode_topics(out / "a0" / "episodes")
        steps = topics[STEP_TOPIC]
        assert [s["authority"] for s in steps][-1] == "estop" and len(steps) == 9 and steps[-1]["terminated"]
        assert steps[-1]["sent"] == [0.0, 0.0, 0.0, 0.0]
        assert not any(s["intervened"] for s in steps)  # a takeover with no key held: hold steps, no lesson
        assert [s["step"] for s in steps if s["authority"] == "hold"] == [4, 5, 6, 7, 8]
        assert statuses[0]["estop_steps"] == 1 and statuses[0]["episodes"] >= 2  # cleared, then went on
        runs.append([(e["step"], e["kind"], e["detail"]) for e in topics[AUTHORITY_TOPIC]])
        assert statuses[0]["operator"]["rejected_stale"] == 1
        assert statuses[0]["operator"]["rejected_out_of_order"] == 1
    assert runs[0] == runs[1]  # the same script gives the same timeline and rejections


@pytest.mark.slow
def test_scripted_supervisor_takes_over_on_the_failure_slice_and_hands_back(tmp_path: Path):
    cfg = load_config(overrides=["cell.slice=tight-offset", "actor.mode=nominal", "operator.mode=scripted"])
    _, statuses = run_in_process_block(cfg, tmp_path, [("a0", tmp_path / "a0", 600, 3)])
    st = statuses[0]
    op = run_in_process_block.operators[0]
    assert st["operator"]["takeovers"] == sum(op["triggers"].values()) > 0
    assert st["operator"].get("reply_timeouts", 0) == 0
    assert st["supervisor_view"]["frames"] == 0 and st["supervisor_view"]["render_s"] == 0  # nobody looked
    # every takeover on the MCAP timeline is followed by its handback approval
    for f in sorted((tmp_path / "a0" / "episodes").glob("*.mcap")):
        kinds = [e["kind"] for e in read_topics(f).get(AUTHORITY_TOPIC, [])]
        assert kinds.count("controller_acceptance") == kinds.count("handback_approval")
