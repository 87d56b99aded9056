"""At-least-once delivery of transition batches: keep every batch until the learner
says it is persisted; re-send on a new learner incarnation or after a timeout.

zenoh's reliability setting retransmits nothing across a restart, so this layer
owns sequence numbers and acknowledgements; the learner de-duplicates by
(actor, episode, step), which makes re-sending harmless.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

from hil.messages import Ack

__all__ = ["Outbox"]


@dataclass
class _Entry:
    payload: bytes
    size: int
    sent_at: float
    sends: int = 1


@dataclass
class Outbox:
    actor: str
    publish: Callable[[bytes], None]
    resend_after_s: float = 3.0
    clock: Callable[[], float] = time.monotonic
    seq: int = 0
    pending: dict[int, _Entry] = field(default_factory=dict)
    sent_transitions: int = 0
    resent_batches: int = 0
    learner: str | None = None  # incarnation of the learner we last heard from
    arrived: int = 0  # highest seq the learner holds in memory (1..arrived all there)
    learner_received: int = 0
    learner_covered: float = 0.0  # transitions the learner's updates pay for (its ack says)

    def send(self, payload_for_seq: Callable[[int], bytes], n: int) -> int:
        self.seq += 1
        payload = payload_for_seq(self.seq)
        self.pending[self.seq] = _Entry(payload, n, self.clock())
        self.sent_transitions += n
        self.publish(payload)
        return self.seq

    def on_ack(self, ack: Ack) -> None:
        persisted = ack.persisted.get(self.actor, 0)
        for s in [s for s in self.pending if s <= persisted]:
            del self.pending[s]
        restarted = self.learner is not None and ack.learner != self.learner
        self.learner = ack.learner
        self.arrived = ack.arrived.get(self.actor, 0)
        self.learner_received, self.learner_covered = ack.received, ack.covered
        if restarted:  # a new learner incarnation lost whatever it had not persisted
            self.resend(lambda e: True)

    def resend(self, which: Callable[[_Entry], bool]) -> int:
        n = 0
        for s in sorted(self.pending):
            e = self.pending[s]
            if which(e):
                self.publish(e.payload)
                e.sent_at, e.sends = self.clock(), e.sends + 1
                n += 1
        self.resent_batches += n
        return n

    def tick(self) -> None:
        """Re-send batches that have not arrived `resend_after_s` after their last send (lost in transit)."""
        now = self.clock()
        for s in sorted(self.pending):
            e = self.pending[s]
            if s > self.arrived and now - e.sent_at > self.resend_after_s:
                self.publish(e.payload)
                e.sent_at, e.sends = now, e.sends + 1
                self.resent_batches += 1

    def lead(self) -> float:
        """How far (in transitions) the actors are ahead of what the learner's updates cover:
        what the learner holds plus what of ours has not arrived, minus what its updates paid for."""
        in_flight = sum(e.size for s, e in self.pending.items() if s > self.arrived)
        return (self.learner_received + in_flight) - self.learner_covered

    @property
    def unacked(self) -> int:
        return sum(e.size for e in self.pending.values())
