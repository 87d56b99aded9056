"""The actor's link to the budget keeper: one step charge per control step, and the rule
that step k waits until the keeper has leased it (`hil.budgets.lease`): up to
`block.lease_max_steps` ahead of the meters far from every limit, one step past the last
metered step near one, so that a halt at a limit leaves every actor at most one control
step past it. A charge left unanswered for `resend_s` is sent again (the keeper counts each
tick once), so a charge or a grant lost while the links come up costs a second, not the
block, and never an unmetered step. A grant whose number is not above the last one taken is
ignored and counted (`keeper_stale_grants`). Within a lease the charges go out in groups of
`batch_steps` (one publish each, `StepCharges`); a group is sent early when the lease is
spent, on a halt and at an episode's end."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace

from hil.actors.hooks import ActorHook, EpisodeEnd, StepDone, StepStart
from hil.codec import Rejections
from hil.events import StepCharge, StepCharges, encode_event
from hil.inbox import Inbox
from hil.keys import Keys
from hil.messages import KeeperAck

__all__ = ["MeterLink", "KeeperLost", "charge_batch_steps"]


def charge_batch_steps(lease_max_steps: int) -> int:
    """Charges per message under leases of up to `lease_max_steps`: a quarter of the lease, so
    the keeper hears of a lease's use three quarters before it is spent."""
    return max(1, lease_max_steps // 4)


class KeeperLost(RuntimeError):
    """No word from the keeper for too long: the actor stops rather than run unmetered."""


class MeterLink(ActorHook):
    """Before a step: wait for the keeper to have metered the previous one (or stop on a
    halt). After it: charge it."""

    RANK = {"before": 0, "after": 50}  # the turn comes first; the charge after the record

    def __init__(self, actor_id: str, transport, keys: Keys, period_s: float, supervised: bool,
                 timeout_s: float = 10.0, resend_s: float = 1.0, halted: Callable[[], bool] = lambda: False,
                 rejections: Rejections | None = None, batch_steps: int = 1) -> None:
        self.id, self.transport, self.keys = actor_id, transport, keys
        self.period_s, self.supervised, self.timeout_s, self.resend_s = period_s, supervised, timeout_s, resend_s
        self.halted = halted
        self.acks: Inbox[KeeperAck] = Inbox(KeeperAck.from_bytes, rejections or Rejections(f"actor {actor_id} meter"))
        self.acks.subscribe(transport, keys.keeper)
        self.tick = 0  # steps charged so far
        self.metered = 0  # the keeper's last metered tick for this actor
        self.lease = 1  # the last tick this actor may charge (the first needs no grant)
        self.grant_seq = -1
        self.stale_grants = 0
        self.lease_waits = 0  # steps that had to wait for a grant
        self._heard_at = 0.0  # monotonic time of the last ack taken
        self.batch_steps = max(1, batch_steps)
        self._pending: list[StepCharge] = []  # charged, not yet sent
        self.budget_left = 1.0
        self.waited_s = 0.0
        self._touching = False
        self._last_charge = b""  # the encoded charge of `tick`, for a resend
        self._last_record: StepCharge | None = None
        self.resent = 0
        self.resynced = 0

    def _read(self, block_s: float) -> None:
        for ack in self.acks.drain(block_s):
            if ack.seq <= self.grant_seq:
                self.stale_grants += 1  # a replayed or reordered grant: its lease may be one already spent
                continue
            self.grant_seq = ack.seq
            self._heard_at = time.monotonic()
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
            self.lease = max(self.lease, ack.lease(self.id))
            self.budget_left = ack.budget_left

    def wait_turn(self, halted: Callable[[], bool] | None = None) -> bool:
        """Before a step: True once the next tick is leased; False on a halt."""
        halted = halted or self.halted
        start = last_send = time.monotonic()
        self._read(0.0)
        if self.tick + 1 > self.lease or halted():
            self.flush()  # the keeper must see these charges to grant more
        self.lease_waits += self.tick + 1 > self.lease
        while self.tick + 1 > self.lease:
            if halted():
                return False
            now = time.monotonic()
            # Acks without a grant (others' leases come first near a limit) are the keeper alive.
            if now - max(start, self._heard_at) > self.timeout_s:
                raise KeeperLost(f"actor {self.id}: no word from the keeper for {self.timeout_s:.0f} s")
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
        self._pending.append(rec)
        # A quarter of the lease in hand at most, so that the keeper hears in time to extend it.
        due = max(1, min(self.batch_steps, (self.lease - self.metered) // 4))
        if len(self._pending) >= due or self.tick + 1 > self.lease:
            self.flush()

    def flush(self) -> None:
        """Send the charges not sent yet (one message); the last message is kept for a resend."""
        if not self._pending:
            return
        rows, self._pending = tuple(self._pending), []
        self._last_charge = encode_event(rows[0] if len(rows) == 1 else StepCharges(self.id, rows))
        self.transport.publish(self.keys.events(self.id), self._last_charge)

    # -- as an actor hook -----------------------------------------------------------------------
    def before(self, step: StepStart) -> StepStart:
        waited = self.waited_s
        if not self.wait_turn():
            return replace(step, go=False)
        return replace(step, paused_s=step.paused_s + self.waited_s - waited)  # the cell waited for its lease

    def after(self, step: StepDone) -> StepDone:
        self.charge(step.episode, step.t, step.record.force_n, step.projection.flags.rejected_stale)
        if step.terminated or step.truncated or step.quota_hit:
            self.flush()  # the episode's last charges go before its reset records
        return step

    def end(self, end: EpisodeEnd) -> EpisodeEnd:
        self.flush()
        return end

    def counters(self) -> dict:
        return {"metered_ticks": self.tick, "keeper_wait_s": self.waited_s, "keeper_resent": self.resent,
                "keeper_resynced": self.resynced, "keeper_stale_grants": self.stale_grants,
                "keeper_lease_waits": self.lease_waits}
