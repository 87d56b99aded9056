"""The learner service's persistence timing: what arrives when the learner has caught up is
made durable (and acked) at once, not at the next periodic checkpoint."""

import queue

import numpy as np

from hil.config import load_config
from hil.messages import Ack, TransitionBatch


def _batch(version: str, seq: int, n: int = 5) -> TransitionBatch:
    z = np.zeros((n, 33), np.float32)
    return TransitionBatch("a0", seq, 0, z, z, np.zeros((n, 4), np.float32), np.zeros(n, np.float32),
                           *[np.zeros(n, np.uint8)] * 4, np.full(n, seq, np.int64), np.arange(n, dtype=np.int64),
                           reward_version=version)


def test_a_caught_up_learner_persists_and_acks_once_the_actors_go_quiet(tmp_path):
    from hil.learner.service import QUIET_PERSIST_S, LearnerService
    from hil.transport import Bus

    now = [0.0]
    cfg = load_config(overrides=["learner.warmup_transitions=1000", "learner.checkpoint_every_s=10.0"])
    bus = Bus()
    service = LearnerService(cfg, tmp_path / "learner", bus.transport(), 33, 4, clock=lambda: now[0])
    acks: queue.Queue = queue.Queue()
    bus.transport().subscribe(service.keys.acks, acks)
    def drained_acks() -> list[dict]:
        out = []
        while not acks.empty():
            _, payload = acks.get_nowait()  # (key, payload)
            out.append(Ack.from_bytes(payload).persisted)
        return out

    bus.transport().publish(service.keys.transitions("a0"), _batch(service.reward_version, 1).to_bytes())
    now[0] = 0.1
    service.step()  # arrived; in warm-up, so no update is owed, but batches may still be coming
    assert service.replay.received == 5 and service.replay.has_pending
    assert all(p.get("a0", 0) == 0 for p in drained_acks())
    now[0] = 0.1 + QUIET_PERSIST_S + 0.01  # quiet for a moment, far from the 10 s checkpoint
    service.step()
    assert not service.replay.has_pending and list((tmp_path / "learner" / "replay").glob("seg-*.safetensors"))
    assert drained_acks()[-1]["a0"] == 1  # the actor's drain may end now
    # while batches keep arriving, nothing is persisted between checkpoints
    for k, t in ((2, 1.0), (3, 1.3)):
        bus.transport().publish(service.keys.transitions("a0"), _batch(service.reward_version, k).to_bytes())
        now[0] = t
        service.step()
    assert service.replay.has_pending and all(p.get("a0", 0) <= 1 for p in drained_acks())


def test_while_the_losses_compile_the_learner_acks_and_beats_but_does_not_update(tmp_path, monkeypatch):
    """The compiled losses are warmed up in a thread of their own while the actors start; the
    loop goes on draining and acking (no silence that would look like loss), and the first
    update waits for the compilation to end."""
    import threading

    from hil.learner.rlpd import RLPDAgent
    from hil.learner.service import LearnerService
    from hil.transport import Bus

    release, started = threading.Event(), threading.Event()
    monkeypatch.setattr(RLPDAgent, "compiles", property(lambda self: True))
    monkeypatch.setattr(RLPDAgent, "warm_up", lambda self: (started.set(), release.wait(30)))
    cfg = load_config(overrides=["learner.warmup_transitions=2", "learner.utd=1", "learner.batch_size=4",
                                 "learner.hidden=[8, 8]"])
    bus = Bus()
    service = LearnerService(cfg, tmp_path / "learner", bus.transport(), 33, 4)
    acks: queue.Queue = queue.Queue()
    bus.transport().subscribe(service.keys.acks, acks)
    assert started.wait(10) and service.warming
    bus.transport().publish(service.keys.transitions("a0"), _batch(service.reward_version, 1).to_bytes())
    service._last_beat = -1.0
    service.step()
    assert service.replay.received == 5 and service.agent.critic_updates == 0  # owed, but compiling
    _, payload = acks.get(timeout=5)
    assert Ack.from_bytes(payload).arrived["a0"] == 1  # acked meanwhile: the actor re-sends nothing
    release.set()
    service._warming.join(5)
    service.step()
    assert not service.warming and service.agent.critic_updates > 0
