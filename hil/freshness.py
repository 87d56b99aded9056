"""No replay: what a signed envelope says about when it was sent, and the receiver's memory of it.

Every signed envelope (`hil.signing`) carries, under its signature:

    run          8 bytes   the launcher's id for this run of the block: a fresh one at every
                           start and `--resume`, handed to each process it starts (and in a
                           remote actor's join file)
    incarnation  16 bytes  the sender's own id, chosen at its process start: its start time
                           (µs since the epoch, u64) then 8 random bytes
    counter      u64       per sender, from 1, one more for every message it signs

A receiver (`Freshness.check`) refuses, and counts as `replayed`:
- an envelope of another run: nothing captured before a resume is taken after it;
- an incarnation older than the newest it knows of that sender (a restarted sender's
  predecessor), or older than the one the launcher announces;
- a counter not above the highest it took from that incarnation on the same key.

The launcher announces (key hil/<block>/roster, twice a second) each principal's
incarnation and the highest counter it had taken from it a second before. A block process
holds what it receives until the first announcement has come, so that a process started or
restarted mid-run does not take a message captured before it started: the announcement's
floors refuse those. What a floor cannot refuse: a message of the sender's current
incarnation from the last 1–1.5 s before the receiver started, which it never received.
"""

from __future__ import annotations

import json
import os
import struct
import threading
import time
from dataclasses import dataclass

__all__ = ["Envelope", "Freshness", "new_incarnation", "incarnation_start_us", "new_run_id", "ENVELOPE_BYTES",
           "roster_payload", "read_roster"]

ENVELOPE_BYTES = 8 + 16 + 8


def new_run_id() -> str:
    return os.urandom(8).hex()


def new_incarnation() -> bytes:
    return struct.pack(">Q", time.time_ns() // 1000) + os.urandom(8)


def incarnation_start_us(incarnation: bytes) -> int:
    return struct.unpack(">Q", incarnation[:8])[0]


@dataclass(frozen=True)
class Envelope:
    run: bytes  # 8 bytes
    incarnation: bytes  # 16 bytes
    counter: int

    def to_bytes(self) -> bytes:
        return self.run + self.incarnation + struct.pack(">Q", self.counter)

    @classmethod
    def from_bytes(cls, data: bytes) -> "Envelope":
        return cls(data[:8], data[8:24], struct.unpack(">Q", data[24:32])[0])


def roster_payload(table: dict[str, tuple[bytes, int]]) -> bytes:
    return json.dumps({p: [inc.hex(), n] for p, (inc, n) in sorted(table.items())}).encode()


def read_roster(payload: bytes) -> dict[str, tuple[bytes, int]]:
    """The launcher's table; ValueError on anything malformed."""
    raw = json.loads(payload)
    if not isinstance(raw, dict):
        raise ValueError("the roster is not an object")
    out = {}
    for p, entry in raw.items():
        inc, n = bytes.fromhex(entry[0]), int(entry[1])
        if len(inc) != 16 or n < 0:
            raise ValueError(f"bad roster entry for {p!r}")
        out[str(p)] = (inc, n)
    return out


class Freshness:
    """The receiver's memory: per sender, its newest incarnation, the launcher's floor for it, and
    the highest counter taken on each key. Counters are compared per key because zenoh keeps a
    publisher's order on one key, not across keys (a small ack may overtake a large checkpoint)."""

    def __init__(self, run: bytes) -> None:
        self.run = run
        self._known: dict[str, tuple[bytes, int, dict[str, int]]] = {}
        self._lock = threading.Lock()

    def check(self, principal: str, key: str, env: Envelope) -> str:
        """'' and the envelope recorded, or why it is refused (a replay)."""
        if env.run != self.run:
            return "replayed"  # another run of the block
        with self._lock:
            known = self._known.get(principal)
            if known is None or (env.incarnation != known[0]
                                 and incarnation_start_us(env.incarnation) > incarnation_start_us(known[0])):
                known = self._known[principal] = (env.incarnation, 0, {})
            inc, floor, highest = known
            if env.incarnation != inc:
                return "replayed"  # a predecessor of the sender's current process
            if env.counter <= max(floor, highest.get(key, 0)):
                return "replayed"
            highest[key] = env.counter
        return ""

    def announce(self, table: dict[str, tuple[bytes, int]]) -> None:
        """The launcher's roster: a sender not known yet, or known by an older incarnation, is
        taken as announced, with its floor. A known one keeps its own counters: a floor raised
        under a live receiver could refuse a message still in flight on another key."""
        with self._lock:
            for p, (inc, floor) in table.items():
                known = self._known.get(p)
                if known is None or incarnation_start_us(inc) > incarnation_start_us(known[0]):
                    self._known[p] = (inc, floor, {})

    def table(self) -> dict[str, tuple[bytes, int]]:
        """principal → (incarnation, the highest counter taken from it on any key)."""
        with self._lock:
            return {p: (inc, max([floor, *highest.values()])) for p, (inc, floor, highest) in self._known.items()}
