"""At-least-once delivery of transition batches: keep every batch until the learner
says it is persisted; re-send on a new learner incarnation or after a timeout.

zenoh's reliability setting retransmits nothing across a restart, so this layer
owns sequence numbers and acknowledgements; the learner de-duplicates by
(actor, episode, step), which makes re-sending harmless.

With a `spool` folder the outbox survives its own process: each batch is written there
(seq-<seq>-<transitions>.bin, write then rename) before it is published and deleted once
persisted, and `high` holds the last sequence number used. A restarted actor's outbox
takes the unpersisted batches back under their own numbers and goes on numbering after
`high`, so the learner's per-actor sequence never has a gap or a number used twice
(either would stall flow control, or drop data as already persisted).

An episode's last batch is *held* (`hold`: spooled as held-<seq>-<n>-e<episode>.bin, not
published) until the episode's MCAP record is closed, then `release`d. A process killed in
between leaves a held batch whose episode has no closed record: the successor drops it and
reuses its number (it was never published), or publishes it when the record did close
(`settle_held`). So the learner never holds an episode the records do not, and vice versa.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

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
    spool: Path | None = None
    restored: int = 0  # batches taken back from the spool at start
    held: dict[int, tuple[_Entry, int]] = field(default_factory=dict)  # seq → (batch, episode), not yet published
    last_ack_at: float = float("-inf")  # our clock when the learner's last ack came

    def __post_init__(self) -> None:
        if self.spool is None:
            return
        self.spool = Path(self.spool)
        self.spool.mkdir(parents=True, exist_ok=True)
        try:
            self.seq = max(self.seq, int((self.spool / "high").read_text()))
        except (OSError, ValueError):
            pass
        for f in sorted(self.spool.glob("seq-*.bin")):
            _, seq, size = f.stem.split("-")
            # sent_at 0: re-sent at the first tick after an ack that does not count it as arrived
            self.pending[int(seq)] = _Entry(f.read_bytes(), int(size), 0.0)
            self.seq = max(self.seq, int(seq))
        for f in sorted(self.spool.glob("held-*.bin")):
            _, seq, size, episode = f.stem.split("-")
            self.held[int(seq)] = (_Entry(f.read_bytes(), int(size), 0.0, sends=0), int(episode[1:]))
            self.seq = max(self.seq, int(seq))
        self.restored = len(self.pending) + len(self.held)

    def _spool_file(self, seq: int, size: int) -> Path:
        return self.spool / f"seq-{seq:09d}-{size}.bin"

    def _write(self, path: Path, data: bytes) -> None:
        tmp = path.with_name("." + path.name)
        tmp.write_bytes(data)
        os.replace(tmp, path)

    def send(self, payload_for_seq: Callable[[int], bytes], n: int) -> int:
        self.seq += 1
        payload = payload_for_seq(self.seq)
        if self.spool is not None:  # durable before visible: a restart re-sends it under this number
            self._write(self._spool_file(self.seq, n), payload)
            self._write(self.spool / "high", str(self.seq).encode())
        self.pending[self.seq] = _Entry(payload, n, self.clock())
        self.sent_transitions += n
        self.publish(payload)
        return self.seq

    def _held_file(self, seq: int, size: int, episode: int) -> Path:
        return self.spool / f"held-{seq:09d}-{size}-e{episode}.bin"

    def hold(self, payload_for_seq: Callable[[int], bytes], n: int, episode: int) -> int:
        """Number and spool an episode's batch without publishing it (see the module's doc)."""
        self.seq += 1
        payload = payload_for_seq(self.seq)
        if self.spool is not None:
            self._write(self._held_file(self.seq, n, episode), payload)
            self._write(self.spool / "high", str(self.seq).encode())
        self.held[self.seq] = (_Entry(payload, n, 0.0, sends=0), episode)
        return self.seq

    def release(self) -> None:
        """Publish every held batch (its episode's record is closed)."""
        for seq in sorted(self.held):
            entry, episode = self.held.pop(seq)
            if self.spool is not None:
                os.replace(self._held_file(seq, entry.size, episode), self._spool_file(seq, entry.size))
            entry.sent_at, entry.sends = self.clock(), 1
            self.pending[seq] = entry
            self.sent_transitions += entry.size
            self.publish(entry.payload)

    def settle_held(self, unrecorded: Callable[[int], bool]) -> int:
        """At a restart: drop the held batches whose episode has no closed record (`unrecorded`),
        newest first, reusing their numbers (never published: no gap, no number used twice);
        publish the others. Returns how many were dropped."""
        dropped = 0
        for seq in sorted(self.held, reverse=True):
            entry, episode = self.held[seq]
            if seq != self.seq or not unrecorded(episode):
                break
            del self.held[seq]
            if self.spool is not None:
                self._held_file(seq, entry.size, episode).unlink(missing_ok=True)
                self._write(self.spool / "high", str(seq - 1).encode())
            self.seq, dropped = seq - 1, dropped + 1
        self.release()
        return dropped

    def on_ack(self, ack: Ack) -> None:
        persisted = ack.persisted.get(self.actor, 0)
        for s in [s for s in self.pending if s <= persisted]:
            entry = self.pending.pop(s)
            if self.spool is not None:
                self._spool_file(s, entry.size).unlink(missing_ok=True)
        restarted = self.learner is not None and ack.learner != self.learner
        self.learner = ack.learner
        self.last_ack_at = self.clock()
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
        """Re-send batches lost in transit: those that an ack which came `resend_after_s` or more
        after their last send still does not count as arrived.

        Silence is not loss: a learner busy in one long update (its first, compiled one took
        25-45 s) acks nothing meanwhile, and re-sending every batch every `resend_after_s`
        then made a healthy block send 1.1-1.2x its transitions. A learner that restarted says
        so in its next ack (a new incarnation: everything pending goes again, `on_ack`)."""
        for s in sorted(self.pending):
            e = self.pending[s]
            if s > self.arrived and self.last_ack_at - e.sent_at >= self.resend_after_s:
                now = self.clock()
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
