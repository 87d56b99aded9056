"""The actor's link to the budget keeper: one step charge per control step, and the rule
that step k waits until step k−1 is metered — so that a halt at a limit leaves every
actor at most one control step past it. A charge left unanswered for `resend_s` is sent
again (the keeper counts each tick once), so a charge lost while the links come up
costs a second, not the block."""

from __future__ import annotations

import queue
import time
from collections.abc import Callable

from hil.codec import CodecError
from hil.events import StepCharge, encode_event
from hil.keys import Keys
from hil.messages import KeeperAck

__all__ = ["MeterLink", "KeeperLost"]


class KeeperLost(RuntimeError):
    """No word from the keeper for too long: the actor stops rather than run unmetered."""


class MeterLink:
    def __init__(self, actor_id: str, transport, keys: Keys, period_s: float, supervised: bool,
                 timeout_s: float = 10.0, resend_s: float = 1.0) -> None:
        self.id, self.transport, self.keys = actor_id, transport, keys
        self.period_s, self.supervised, self.timeout_s, self.resend_s = period_s, supervised, timeout_s, resend_s
        self.inbox: queue.Queue = queue.Queue()
        transport.subscribe(keys.keeper, self.inbox)
        self.tick = 0  # steps charged so far
        self.metered = 0  # the keeper's last metered tick for this actor
        self.budget_left = 1.0
        self.waited_s = 0.0
        self._touching = False
        self._last_charge = b""  # the encoded charge of `tick`, for a resend
        self.resent = 0

    def _read(self, block_s: float) -> None:
        try:
            items = [self.inbox.get(timeout=block_s) if block_s > 0 else self.inbox.get_nowait()]
        except queue.Empty:
            return
        while not self.inbox.empty():
            items.append(self.inbox.get_nowait())
        for _, payload in items:
            try:
                ack = KeeperAck.from_bytes(payload)
            except CodecError:
                continue
            self.metered = max(self.metered, ack.metered.get(self.id, 0))
            self.budget_left = ack.budget_left

    def wait_turn(self, halted: Callable[[], bool]) -> bool:
        """Before a step: True once the previous step is metered; False on a halt."""
        start = last_send = time.monotonic()
        self._read(0.0)
        while self.metered < self.tick:
            if halted():
                return False
            now = time.monotonic()
            if now - start > self.timeout_s:
                raise KeeperLost(f"actor {self.id}: the keeper metered nothing for {self.timeout_s:.0f} s")
            if now - last_send > self.resend_s:
                last_send = now
                self.resent += 1
                self.transport.publish(self.keys.events(self.id), self._last_charge)
            self._read(0.02)
        self.waited_s += time.monotonic() - start
        return not halted()

    def charge(self, episode: int, step: int, force_n: float, deadline_miss: bool) -> None:
        self.tick += 1
        onset = force_n > 2.0 and not self._touching
        self._touching = force_n > 2.0
        rec = StepCharge(self.id, self.tick, episode, step, self.period_s, force_n, onset, self.supervised,
                         deadline_miss)
        self._last_charge = encode_event(rec)
        self.transport.publish(self.keys.events(self.id), self._last_charge)
