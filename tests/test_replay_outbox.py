"""De-duplication by (actor, episode, step), persisted segments, and at-least-once re-sending."""

import numpy as np

from hil.actors.outbox import Outbox
from hil.learner.replay import ReplayStore
from hil.messages import Ack
from test_codec import _batch


def test_duplicates_are_dropped_and_interventions_join_both_buffers():
    store = ReplayStore(25, 4, 1000)
    b = _batch(n=5)  # all intervened
    assert store.ingest(b) == 5
    assert store.ingest(b) == 0 and store.duplicates == 5
    assert len(store.online) == 5 and len(store.demo) == 5 and store.intervened == 5


def test_contiguous_seq_waits_for_gaps():
    store = ReplayStore(25, 4, 1000)
    store.ingest(_batch(seq=1))
    store.ingest(_batch(seq=3))
    assert store.contiguous_seq("a0") == 1


def test_segments_round_trip(tmp_path):
    store = ReplayStore(25, 4, 1000)
    store.ingest(_batch(n=4, seq=1))
    path = store.persist(tmp_path, 1, {"a0": 1})
    again = ReplayStore(25, 4, 1000)
    again.load_segment(path)
    assert again.received == 4 and again.contiguous_seq("a0") == 1
    assert again.ingest(_batch(n=4, seq=1)) == 0  # what was persisted is never counted twice
    assert np.array_equal(again.online.data["obs"][:4], store.online.data["obs"][:4])


def test_sampling_mixes_demo_and_online_at_the_ratio():
    store = ReplayStore(3, 1, 100)
    store.add_demos({"obs": np.ones((10, 3), np.float32), "action": np.ones((10, 1), np.float32),
                     "reward": np.ones(10, np.float32), "next_obs": np.ones((10, 3), np.float32),
                     "terminated": np.zeros(10, np.float32)})
    store.online.add(obs=np.zeros((10, 3), np.float32), action=np.zeros((10, 1), np.float32),
                     reward=np.zeros(10, np.float32), next_obs=np.zeros((10, 3), np.float32),
                     terminated=np.zeros(10, np.float32))
    batch = store.sample(64, 0.25, np.random.default_rng(0))
    assert batch["reward"].shape == (64,)
    assert int(batch["reward"].sum()) == 16


def test_outbox_forgets_persisted_and_resends_after_learner_restart():
    sent = []
    clock = [0.0]
    box = Outbox("a0", sent.append, resend_after_s=1.0, clock=lambda: clock[0])
    for i in range(3):
        box.send(lambda seq: f"batch{seq}".encode(), 10)
    box.on_ack(Ack("L1", {"a0": 1}, {"a0": 3}, 30, 0))
    assert sorted(box.pending) == [2, 3]
    clock[0] = 5.0
    box.tick()
    assert len(sent) == 3  # arrived in memory: no timeout re-send
    box.on_ack(Ack("L2", {"a0": 1}, {}, 10, 0))  # the learner restarted and lost 2 and 3
    assert sent[-2:] == [b"batch2", b"batch3"] and box.resent_batches == 2


def test_outbox_resends_what_never_arrived():
    sent = []
    clock = [0.0]
    box = Outbox("a0", sent.append, resend_after_s=1.0, clock=lambda: clock[0])
    box.send(lambda seq: b"x", 5)
    box.on_ack(Ack("L1", {}, {}, 0, 0))
    clock[0] = 2.0
    box.tick()
    assert sent == [b"x", b"x"]
