"""The actor's link to the budget keeper: one step charge per control step, and the rule
that step k waits until step k−1 is metered — so that a halt at a limit leaves every
actor at most one control step past it. A charge left unanswered for `resend_s` is sent
again (the keeper counts each tick once), so a charge lost while the links come up
costs a second, not the block."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace

from hil.actors.hooks import ActorHook, StepDone, StepStart
from hil.codec import Rejections
from hil.events import StepCharge, encode_event
from hil.inbox import Inbox
from hil.keys import Keys
from hil.messages import KeeperAck

__all__ = ["MeterLink", "KeeperLost"]


class KeeperLost(RuntimeError):
    """No word from the keeper for too long: the actor stops rather than run unmetered."""


class MeterLink(ActorHook):
    """Before a step: wait for the keeper to have metered the previous one (or stop on a
    halt). After it: charge it."""

    RANK = {"before": 0, "after": 50}  # the turn comes first; the charge after the record

    def __init__(self, actor_id: str, transport, keys: Keys, period_s: float, supervised: bool,
                 timeout_s: float = 10.0, resend_s: float = 1.0, halted: Callable[[], bool] = lambda: False,
                 rejections: Rejections | None = None) -> None:
        self.id, self.transport, self.keys = actor_id, transport, keys
        self.period_s, self.supervised, self.timeout_s, self.resend_s = period_s, supervised, timeout_s, resend_s
        self.halted = halted
        self.acks: Inbox[KeeperAck] = Inbox(KeeperAck.from_bytes, rejections or Rejections(f"actor {actor_id} meter"))
        self.acks.subscribe(transport, keys.keeper)
        self.tick = 0  # steps charged so far
        self.metered = 0  # the keeper's last metered tick for this actor
        self.budget_left = 1.0
        self.waited_s = 0.0
        self._touching = False
        self._last_charge = b""  # the encoded charge of `tick`, for a resend
        self._last_record: StepCharge | None = None
        self.resent = 0
        self.resynced = 0

    def _read(self, block_s: float) -> None:
        for ack in self.acks.drain(block_s):
            count = ack.metered.get(self.id, 0)
            if count > self.tick:
                # The keeper metered ticks this process never sent: a killed predecessor's
                # steps after its last snapshot. Go on after them, charging the last step again
                # (the keeper took it for a resend), so that no step runs unmetered.
                self.resynced += 1
                self.tick = count
                if self._last_record is not None:
                    self._publish(replace(self._last_record, tick=count + 1))
            self.metered = max(self.metered, count)
            self.budget_left = ack.budget_left

    def wait_turn(self, halted: Callable[[], bool] | None = None) -> bool:
        """Before a step: True once the previous step is metered; False on a halt."""
        halted = halted or self.halted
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
        onset = force_n > 2.0 and not self._touching
        self._touching = force_n > 2.0
        self._publish(StepCharge(self.id, self.tick + 1, episode, step, self.period_s, force_n, onset,
                                 self.supervised, deadline_miss))

    def _publish(self, rec: StepCharge) -> None:
        self.tick, self._last_record = rec.tick, rec
        self._last_charge = encode_event(rec)
        self.transport.publish(self.keys.events(self.id), self._last_charge)

    # -- as an actor hook -----------------------------------------------------------------------
    def before(self, step: StepStart) -> StepStart:
        return step if self.wait_turn() else StepStart(step.episode, step.t, step.state, step.base, step.next_tick,
                                                       go=False)

    def after(self, step: StepDone) -> StepDone:
        self.charge(step.episode, step.t, step.record.force_n, step.projection.flags.rejected_stale)
        return step

    def counters(self) -> dict:
        return {"metered_ticks": self.tick, "keeper_wait_s": self.waited_s, "keeper_resent": self.resent,
                "keeper_resynced": self.resynced}
