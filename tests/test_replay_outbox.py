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
    online_only = ReplayStore(25, 4, 1000, interventions_to_demo=False)  # learner.interventions_to_demo
    assert online_only.ingest(b) == 5
    assert len(online_only.online) == 5 and len(online_only.demo) == 0 and online_only.intervened == 5


def test_intervention_penalty_lands_on_the_policy_step_before_each_takeover(tmp_path):
    from dataclasses import replace
    b = _batch(n=8)
    # steps 0..7 of episode 7; the operator holds steps 2-3 and 6 (step 5 was a hold: not sent)
    flags = np.array([0, 0, 1, 1, 0, 0, 1, 0], np.uint8)
    rows = np.array([0, 1, 2, 3, 4, 6, 7, 8])
    b = replace(b, intervened=flags, step=rows.astype(np.int64))
    store = ReplayStore(25, 4, 1000, interventions_to_demo=False, intervention_penalty=0.5)
    store.ingest(b)
    got = store.online.data["reward"][:8]
    want = b.reward.copy()
    want[[1, 5]] -= 0.5  # the policy's last step before each takeover, across the hold
    assert np.allclose(got, want) and store.penalized == 2
    path = store.persist(tmp_path, 1, {"a0": 1})
    again = ReplayStore(25, 4, 1000, intervention_penalty=0.5)
    again.load_segment(path)  # the segment keeps the actor's rewards; the penalty is applied once on load
    assert np.allclose(again.online.data["reward"][:8], want)
    plain = ReplayStore(25, 4, 1000)
    plain.ingest(b)
    assert np.allclose(plain.online.data["reward"][:8], b.reward) and plain.penalized == 0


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


def test_outbox_resends_what_an_ack_after_the_timeout_lacks_and_not_while_the_learner_is_silent():
    sent = []
    clock = [0.0]
    box = Outbox("a0", sent.append, resend_after_s=1.0, clock=lambda: clock[0])
    box.send(lambda seq: b"x", 5)
    box.on_ack(Ack("L1", {}, {}, 0, 0))
    clock[0] = 30.0  # the learner is busy (its first, compiled update): no ack since the send
    box.tick()
    assert sent == [b"x"] and box.resent_batches == 0
    box.on_ack(Ack("L1", {}, {}, 0, 0))  # it acks again, 30 s after the send, without the batch: lost
    box.tick()
    assert sent == [b"x", b"x"] and box.resent_batches == 1
    clock[0] = 30.5
    box.on_ack(Ack("L1", {}, {}, 0, 0))  # half a second after the re-send: not yet due again
    box.tick()
    assert sent == [b"x", b"x"]


def _steps(actor, episode, steps, rewards, terminal_at=None):
    """A batch whose obs[:, 0] and next_obs[:, 0] name the row: 100·episode + step (+0.5 for next)."""
    from dataclasses import replace

    n = len(steps)
    b = _batch(n=n)
    obs = np.zeros((n, 25), np.float32)
    obs[:, 0] = [100 * episode + s for s in steps]
    nxt = obs.copy()
    nxt[:, 0] += 0.5
    term = np.array([s == terminal_at for s in steps], np.uint8)
    return replace(b, actor=actor, obs=obs, next_obs=nxt, reward=np.asarray(rewards, np.float32), terminated=term,
                   intervened=np.zeros(n, np.uint8), episode=np.full(n, episode, np.int64),
                   step=np.asarray(steps, np.int64))


def _rows_by_name(batch):
    return {float(o): (float(r), float(nx), float(t), float(d)) for o, r, nx, t, d in zip(
        batch["obs"][:, 0], batch["reward"], batch["next_obs"][:, 0], batch["terminated"], batch["discount"])}


def test_n_step_returns_follow_one_episode_and_stop_at_gaps_ends_and_terminals():
    store = ReplayStore(25, 4, 1000)
    store.ingest(_steps("a0", 1, [0, 1, 2], [1, 2, 4]))
    store.ingest(_steps("a1", 5, [0, 1], [100, 100]))  # another actor's rows in between: a gap for a0
    store.ingest(_steps("a0", 1, [3, 4], [8, 16]))
    store.ingest(_steps("a0", 2, [0, 1, 2], [1, 1, 1], terminal_at=1))  # a new episode, terminal at step 1
    rows = _rows_by_name(store.sample(4000, 0.0, np.random.default_rng(0), n_step=3, gamma=0.5))
    assert len(rows) == 10
    assert rows[100] == (1 + 0.5 * 2 + 0.25 * 4, 102.5, 0, 0.125)  # three steps
    assert rows[101] == (2 + 0.5 * 4, 102.5, 0, 0.25)  # stops at the gap (a1's rows stored next)
    assert rows[102] == (4, 102.5, 0, 0.5)
    assert rows[103] == (8 + 0.5 * 16, 104.5, 0, 0.25)  # stops at the stored end of episode 1
    assert rows[200] == (1 + 0.5 * 1, 201.5, 1, 0.25)  # stops at the terminal step, which it includes
    assert rows[201] == (1, 201.5, 1, 0.5)
    one = _rows_by_name(store.sample(4000, 0.0, np.random.default_rng(0), n_step=1, gamma=0.5))
    assert one[100] == (1, 100.5, 0, 0.5)  # n_step = 1 is the plain one-step transition


def test_n_step_demo_rows_walk_their_own_episode():
    store = ReplayStore(3, 1, 100)
    obs = np.arange(6, dtype=np.float32)[:, None].repeat(3, 1)
    store.add_demos({"obs": obs, "action": np.zeros((6, 1), np.float32), "reward": np.ones(6, np.float32),
                     "next_obs": obs + 0.5, "terminated": np.zeros(6, np.float32),
                     "episode": np.array([0, 0, 0, 1, 1, 1]), "step": np.array([0, 1, 2, 0, 1, 2])})
    rows = _rows_by_name(store.sample(2000, 1.0, np.random.default_rng(1), n_step=2, gamma=0.9))
    assert rows[0] == (np.float32(1.9), 1.5, 0, np.float32(0.81))
    assert rows[2] == (1, 2.5, 0, np.float32(0.9))  # the last row of demo 0 does not run into demo 1


def test_learner_config_rejects_a_zero_n_step():
    import pytest

    from hil.config import ConfigError, load_config

    assert load_config(None, ["learner.n_step=3"]).learner.n_step == 3
    with pytest.raises(ConfigError, match="n_step"):
        load_config(None, ["learner.n_step=0"])


def test_a_spooled_outbox_survives_its_process_and_never_reuses_a_number(tmp_path):
    sent: list[bytes] = []
    first = Outbox("a0", sent.append, spool=tmp_path / "outbox")
    for i in range(4):
        first.send(lambda seq, i=i: f"batch {i} seq {seq}".encode(), 25)
    first.on_ack(Ack("L1", {"a0": 2}, {"a0": 3}, 100, 0))  # 1, 2 persisted; 3 arrived; 4 in transit
    assert sorted(f.name for f in (tmp_path / "outbox").glob("seq-*")) == ["seq-000000003-25.bin",
                                                                          "seq-000000004-25.bin"]
    # The process dies here. Its successor takes 3 and 4 back under their own numbers ...
    sent.clear()
    second = Outbox("a0", sent.append, spool=tmp_path / "outbox")
    assert sorted(second.pending) == [3, 4] and second.restored == 2 and second.unacked == 50
    second.on_ack(Ack("L1", {"a0": 2}, {"a0": 3}, 100, 0))
    second.tick()  # ... re-sends what never arrived (4), not what the learner holds (3) ...
    assert sent == [b"batch 3 seq 4"]
    assert second.send(lambda seq: b"new", 10) == 5  # ... and numbers on after the last number used
    second.on_ack(Ack("L1", {"a0": 5}, {"a0": 5}, 135, 0))
    assert not second.pending and not list((tmp_path / "outbox").glob("seq-*"))
    third = Outbox("a0", sent.append, spool=tmp_path / "outbox")  # all persisted: nothing back, no reuse
    assert not third.pending and third.send(lambda seq: b"x", 1) == 6


def test_a_held_episode_batch_is_published_only_once_its_record_closed_even_across_a_kill(tmp_path):
    """An episode's batch is spooled and numbered, but published only after the recorder closed
    the episode's record. A successor of a process killed in between drops it and reuses its
    number when the record never closed, and publishes it when it did: the learner and the
    records always agree, and the sequence has no gap."""
    from hil.actors.outbox import Outbox

    for closed in (False, True):
        spool, sent = tmp_path / f"outbox-{closed}", []
        first = Outbox("a0", sent.append, spool=spool)
        first.send(lambda seq: b"mid-%d" % seq, 5)  # an earlier, published batch
        first.hold(lambda seq: b"end-%d" % seq, 7, episode=3)
        assert sent == [b"mid-1"] and first.seq == 2  # held: numbered and on disk, not published
        # (killed here) the successor reads the spool back
        sent.clear()
        second = Outbox("a0", sent.append, spool=spool)
        dropped = second.settle_held(lambda episode: not closed and episode == 3)
        if closed:
            assert dropped == 0 and sent == [b"end-2"] and second.seq == 2 and 2 in second.pending
        else:
            assert dropped == 1 and sent == [] and second.seq == 1 and not list(spool.glob("held-*"))
            assert (spool / "high").read_text() == "1"
            second.send(lambda seq: b"next-%d" % seq, 4)
            assert sent == [b"next-2"]  # the dropped number, reused: no gap for the learner
        assert second.restored == 2
