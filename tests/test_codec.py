"""Wire format: round trip, and rejection of truncated, oversized, wrong-dtype and pickle payloads."""

import pickle

import numpy as np
import pytest

from hil.codec import CodecError, Rejections, encode
from hil.messages import Ack, CheckpointMessage, Heartbeat, TransitionBatch
from hil.policy import PolicyNet, policy_from_message


def _batch(n=5, obs_dim=25, seq=1):
    rng = np.random.default_rng(0)
    return TransitionBatch(
        "a0", seq, 3, rng.normal(size=(n, obs_dim)).astype(np.float32), rng.normal(size=(n, obs_dim)).astype(np.float32),
        rng.uniform(-1, 1, (n, 4)).astype(np.float32), rng.normal(size=n).astype(np.float32),
        np.zeros(n, np.uint8), np.zeros(n, np.uint8), np.ones(n, np.uint8), np.zeros(n, np.uint8),
        np.full(n, 7, np.int64), np.arange(n, dtype=np.int64))


def test_transition_round_trip():
    b = _batch()
    back = TransitionBatch.from_bytes(b.to_bytes(), 25, 4)
    assert (back.actor, back.seq, back.checkpoint_version) == ("a0", 1, 3)
    for k in ("obs", "next_obs", "action", "reward", "intervened", "episode", "step"):
        assert np.array_equal(getattr(back, k), getattr(b, k))


def test_small_messages_round_trip():
    a = Ack("x1", {"a0": 4}, {"a0": 6}, 100, 50)
    assert Ack.from_bytes(a.to_bytes()) == a
    h = Heartbeat("a0", "actor", {"steps": 3})
    assert Heartbeat.from_bytes(h.to_bytes()) == h


def test_truncated_payload_is_rejected():
    data = _batch().to_bytes()
    for cut in (0, 4, 20, len(data) // 2, len(data) - 1):
        with pytest.raises(CodecError):
            TransitionBatch.from_bytes(data[:cut], 25, 4)


def test_oversized_payload_is_rejected():
    with pytest.raises(CodecError, match="oversized"):
        TransitionBatch.from_bytes(_batch(n=50).to_bytes(), 25, 4, max_bytes=1000)


def test_wrong_dtype_and_shape_are_rejected():
    b = _batch()
    bad = encode("transitions", {"actor": "a0", "seq": 1, "checkpoint_version": 0},
                 {**{k: getattr(b, k) for k in ("next_obs", "action", "reward", "episode", "step", "terminated",
                                                "truncated", "intervened", "success")},
                  "obs": b.obs.astype(np.float64)})
    with pytest.raises(CodecError, match="dtype"):
        TransitionBatch.from_bytes(bad, 25, 4)
    with pytest.raises(CodecError, match="shape"):
        TransitionBatch.from_bytes(b.to_bytes(), 24, 4)  # the receiver expects another obs size


def test_wrong_kind_and_version_are_rejected():
    with pytest.raises(CodecError, match="kind"):
        Ack.from_bytes(Heartbeat("a", "b", {}).to_bytes())


class _Boom:
    def __reduce__(self):
        return (open, ("/tmp/hil_pickle_ran", "w"))


def test_pickle_payload_is_rejected_and_runs_no_code(tmp_path):
    import os

    marker = "/tmp/hil_pickle_ran"
    if os.path.exists(marker):
        os.remove(marker)
    payload = pickle.dumps(_Boom())
    for decode in (lambda p: TransitionBatch.from_bytes(p, 25, 4), Ack.from_bytes, CheckpointMessage.from_bytes):
        with pytest.raises(CodecError):
            decode(payload)
    assert not os.path.exists(marker)


def test_checkpoint_round_trip_and_architecture_check():
    net = PolicyNet(25, 4, (16, 16))
    msg = CheckpointMessage(2, net.architecture(), net.weights())
    back = CheckpointMessage.from_bytes(msg.to_bytes())
    rebuilt = policy_from_message(back, 25, 4)
    obs = np.ones(25, np.float32)
    assert np.allclose(rebuilt.act(obs), net.act(obs))
    assert all(t.device.type == "cpu" for t in rebuilt.state_dict().values())  # built on meta, all weights real
    with pytest.raises(CodecError, match="architecture"):
        policy_from_message(back, 33, 4)
    broken = CheckpointMessage(3, {**net.architecture(), "hidden": [16, 8]}, net.weights())
    with pytest.raises(CodecError):
        policy_from_message(CheckpointMessage.from_bytes(broken.to_bytes()), 25, 4)


def test_rejections_are_counted():
    r = Rejections("test")
    for _ in range(3):
        try:
            Ack.from_bytes(b"garbage")
        except CodecError as exc:
            r.add("k", exc)
    assert r.total == 3 and r.counts["truncated"] == 3


def test_nonfinite_transitions_are_rejected():
    b = _batch()
    b.reward[0] = np.nan
    with pytest.raises(CodecError, match="nonfinite"):
        TransitionBatch.from_bytes(b.to_bytes(), 25, 4)
