"""The budget keeper (`python -m hil.budgets.keeper`): its own process in a block.

It subscribes to every actor's `events/<actor>` (step charges, takeovers, human time,
resets), keeps the card's meters, and acknowledges each metered step on
`hil/<block>/keeper` with each actor's lease: the last step it may take. Far from every
limit a lease runs up to `block.lease_max_steps` steps ahead of the meters, so metering
costs an actor no round trip per step; leases are sized (`hil.budgets.lease`) so that when
a meter reaches its limit the keeper halts the block (`halt`, with the reason) and no actor
runs more than one control step past the limit. Meters count cell time; the
keeper's status.json has wall-clock beside it, and each actor's overshoot.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

from hil.budgets.lease import StepBounds, lease_steps, step_bounds
from hil.budgets.card import METER_UNITS, Budget, ExperimentCard, load_card, minutes_by_budget_role
from hil.codec import Rejections
from hil.config import ConfigError, HilConfig
from hil.events import AuthorityEvent, HumanCharge, ResetRecord, StepCharge, StepCharges, decode_event
from hil.inbox import HaltListener, Inbox
from hil.keys import Keys
from hil.proc import process_main
from hil.messages import Halt, Heartbeat, KeeperAck, first_seq
from hil.transport import Bus, Transport, bus_refusals, open_transport

__all__ = ["BudgetKeeper", "run_keeper", "METER_UNITS", "main"]
log = logging.getLogger("hil.keeper")
_SNAPSHOT_S = 2.0  # status.json is rewritten this often while the keeper runs



class BudgetKeeper:
    """Meters from typed events; `charge(record)` returns a Halt the first time a meter
    reaches its limit."""

    def __init__(self, budget: Budget, peak_force_n: float, bounds: StepBounds | None = None, actors: int = 1,
                 max_lease: int = 1) -> None:
        self.budget, self.peak_force_n = budget, peak_force_n
        self.bounds, self.actors, self.max_lease = bounds, actors, max_lease
        self.leases: dict[str, int] = {}  # actor → the last tick it may charge (only ever extended)
        self.grant_seq = first_seq()
        self.used = {k: 0.0 for k in METER_UNITS}
        self.human_by_role: dict[str, float] = {}  # seconds of cell time
        self.deadline_misses = 0
        self.metered: dict[str, int] = {}  # actor → last metered tick
        self.halt: Halt | None = None
        self.halt_ticks: dict[str, int] = {}  # actor → metered tick when the halt was decided
        self.last_tick: dict[str, int] = {}  # actor → last tick seen (also after the halt)

    def charge(self, rec) -> Halt | None:
        if isinstance(rec, StepCharges):  # a group: each charge in order, the first halt returned
            halts = [self.charge(c) for c in rec.charges]
            return next((h for h in halts if h is not None), None)
        u = self.used
        if isinstance(rec, StepCharge):
            gap = rec.tick - self.last_tick.get(rec.actor, 0)
            if gap <= 0:
                return None  # a resent charge: each tick counts once
            self.last_tick[rec.actor] = rec.tick
            if self.halt is not None:
                return None  # past the halt: counted as overshoot, not metered
            # Ticks skipped (gap > 1) ran under a keeper whose record of them was lost (a full
            # disk, a kill between snapshots): each tick is one control step, so they count.
            u["env_steps"] += gap
            u["episodes"] += rec.step == 1
            u["contact_cycles"] += rec.contact_onset
            u["force_impulse_ns"] += rec.force_n * rec.period_s
            u["peak_force_events"] += rec.force_n > self.peak_force_n
            self.deadline_misses += rec.deadline_miss
            if rec.supervised:
                self._human("supervision", rec.period_s)
            self.metered[rec.actor] = rec.tick
        elif isinstance(rec, AuthorityEvent) and rec.kind == "controller_acceptance":
            u["takeovers"] += 1
        elif isinstance(rec, HumanCharge):
            self._human(rec.role, rec.seconds)
        elif isinstance(rec, ResetRecord):
            u["reset_minutes"] += rec.duration_s / 60.0
            u["protective_stops"] += rec.state == "protective_stop"
        if self.halt is None:
            for meter, used, limit, unit in self.limits():
                if used >= limit:
                    self.halt = Halt("keeper", f"meter {meter} reached its limit ({used:.1f} ≥ {limit} {unit})",
                                     meter, float(used), float(limit))
                    self.halt_ticks = dict(self.metered)
                    return self.halt
        return None

    def limits(self):
        """(meter, used, limit, unit) for every meter and every human role's budget."""
        for meter, unit in METER_UNITS.items():
            yield meter, self.used[meter], getattr(self.budget, meter), unit
        roles = self.budget.human_by_role
        for role, minutes in minutes_by_budget_role(self.human_by_role).items():
            yield f"human_minutes.{role}", minutes, getattr(roles, role), "min"

    def _human(self, role: str, seconds: float) -> None:
        self.human_by_role[role] = self.human_by_role.get(role, 0.0) + seconds
        self.used["human_minutes"] += seconds / 60.0

    def grant(self) -> dict[str, int]:
        """Extend each known actor's lease (`hil.budgets.lease`); none past a halt."""
        if self.halt is None and self.bounds is not None and self.max_lease > 1:
            meters = [(m, used, limit) for m, used, limit, _ in self.limits()]
            for actor in sorted(self.last_tick):
                ahead = {a: max(0, self.leases.get(a, self.last_tick[a] + 1) - self.last_tick[a])
                         for a in self.last_tick if a != actor}
                unknown = max(0, self.actors - len(self.last_tick))  # not charged yet: one step each
                k = lease_steps(meters, self.bounds, sum(ahead.values()) + unknown, self.actors, self.max_lease,
                                others_hold=any(ahead.values()))
                self.leases[actor] = max(self.leases.get(actor, 0), self.last_tick[actor] + k)
                # A zero grant leaves the actor at its tick (+1 only before leases were on).
        self.grant_seq += 1
        return dict(self.leases)

    def ack(self) -> KeeperAck:
        leases = self.grant()
        return KeeperAck(dict(self.metered), self.budget_left(), leases, self.grant_seq)

    def budget_left(self) -> float:
        return min(max(0.0, 1.0 - self.used[m] / getattr(self.budget, m)) for m in METER_UNITS)

    def overshoot(self) -> dict[str, int]:
        """Steps each actor ran past the tick metered when the halt was decided."""
        return {a: self.last_tick.get(a, 0) - self.halt_ticks.get(a, self.last_tick.get(a, 0))
                for a in self.last_tick} if self.halt else {}

    def restore(self, status: dict) -> None:
        """Carry on from a predecessor's status.json (a restarted keeper or a resumed block):
        its meters, human time, ticks and halt. Steps charged after its last snapshot (at most
        `_SNAPSHOT_S` of them) are counted as environment steps when the actor's next charge
        skips their ticks; their other meters (force, contact) are lost."""
        for row in status.get("meters", []):
            if row.get("meter") in self.used:
                self.used[row["meter"]] = float(row["used"])
        self.human_by_role = {str(k): float(v) for k, v in status.get("human_seconds_by_role", {}).items()}
        self.deadline_misses = int(status.get("deadline_misses", 0))
        self.metered = {str(k): int(v) for k, v in status.get("metered_ticks", {}).items()}
        self.last_tick = {str(k): int(v) for k, v in status.get("last_ticks", self.metered).items()}
        # Grants after the last snapshot are unknown: take every lease as whole.
        self.leases = {a: t + self.max_lease for a, t in self.last_tick.items()}
        halt = status.get("halt")
        if halt:
            self.halt = Halt("keeper", str(halt["reason"]), str(halt["meter"]), float(halt["used"]),
                             float(halt["limit"]))
            self.halt_ticks = {str(k): int(v) for k, v in status.get("halt_ticks", self.metered).items()}

    def status(self) -> dict:
        return {"meters": [{"meter": m, "used": self.used[m], "limit": getattr(self.budget, m),
                            "unit": METER_UNITS[m]} for m in METER_UNITS],
                "human_seconds_by_role": self.human_by_role, "deadline_misses": self.deadline_misses,
                "halt": None if self.halt is None else {"meter": self.halt.meter, "reason": self.halt.reason,
                                                        "used": self.halt.used, "limit": self.halt.limit},
                "overshoot_steps": self.overshoot(), "metered_ticks": self.metered, "last_ticks": self.last_tick,
                "halt_ticks": self.halt_ticks, "leases": self.leases, "lease_max_steps": self.max_lease}


def run_keeper(cfg: HilConfig, card: ExperimentCard, out: Path | None, bus: Bus | None = None,
               transport: Transport | None = None, stop: Callable[[], bool] = lambda: False,
               linger_s: float = 60.0) -> dict:
    """Meter the block until the launcher's halt (or `stop()`). After its own halt the keeper
    stays: an actor that charges a step after it (one that started late, say, and subscribed
    after the halt went out) gets the halt again instead of waiting for an acknowledgement.
    With no launcher halt it leaves `linger_s` after the last such charge."""
    own = transport is None
    transport = transport or open_transport(cfg.transport, bus, principal="keeper")
    keys = Keys(cfg.transport.block)
    keeper = BudgetKeeper(card.budget, card.thresholds.peak_force_n, step_bounds(cfg),
                          max(1, cfg.block.actors + cfg.block.remote_actors), cfg.block.lease_max_steps)
    restored = out is not None and (out / "status.json").is_file()
    if restored:
        keeper.restore(json.loads((out / "status.json").read_text()))
        log.info("carrying on from %s (budget left %.3f)", out / "status.json", keeper.budget_left())
    rejections = Rejections("keeper")
    events = Inbox(decode_event, rejections).subscribe(transport, keys.all_events)
    halts = HaltListener(transport, keys, rejections)
    t0 = time.monotonic()
    last_beat = last_snapshot = 0.0
    done_at: float | None = None  # when the launcher halted the block
    view = None
    if cfg.viz.live:
        from hil.viewlog import ViewLog

        view = ViewLog.live(cfg.viz.live, cfg.transport.block, "keeper")
    last_charge = t0
    try:
        while not stop():
            batch = events.drain(block_s=0.05)
            straggler = False
            for rec in batch:
                straggler |= keeper.halt is not None and isinstance(rec, StepCharge | StepCharges)
                halt = keeper.charge(rec)
                if halt is not None:
                    log.info("halt: %s", halt.reason)
                    transport.publish(keys.halt, halt.to_bytes())
            now = time.monotonic()
            if batch:
                last_charge = now
            if straggler:
                transport.publish(keys.halt, keeper.halt.to_bytes())
            elif batch and keeper.halt is None:
                transport.publish(keys.keeper, keeper.ack().to_bytes())
            if done_at is None and any(h.by != "keeper" for h in halts.poll()):
                done_at = now  # the launcher's halt: count the stragglers, then leave
            if done_at is not None and now - done_at > 1.0:
                break
            if done_at is None and keeper.halt is not None and now - last_charge > linger_s:
                log.info("no launcher halt and no charge for %.0f s after the halt: leaving", linger_s)
                break
            if out is not None and now - last_snapshot > _SNAPSHOT_S:
                last_snapshot = now
                _write_status(out, {**keeper.status(), "wall_clock_s": now - t0, "run": cfg.transport.run,
                                    "final": False})
                _burn_row(out, keeper, view)
            if now - last_beat > 0.5:
                last_beat = now
                transport.publish(keys.health("keeper"), Heartbeat("keeper", "keeper", {
                    "budget_left": keeper.budget_left(), "halt": keeper.halt.reason if keeper.halt else ""}).to_bytes())
    finally:
        status = {**keeper.status(), "wall_clock_s": time.monotonic() - t0, "run": cfg.transport.run,
                  "rejected": dict(rejections.counts),
                  "bus_refused": bus_refusals(transport), "restored": restored, "final": True}
        if out is not None:
            _write_status(out, status)
            _burn_row(out, keeper, view)
        if view is not None:
            view.close()
        if own:
            transport.close()
    return status


def _burn_row(out: Path, keeper: BudgetKeeper, view) -> None:
    """One line of keeper/burn.jsonl: each meter's (and human role's) fraction left (the rerun
    view's budget burn-down, live and afterwards)."""
    left = {m: max(0.0, 1.0 - used / limit) if limit else 1.0 for m, used, limit, _ in keeper.limits()}
    row = {"stamp": time.time(), "left": left}
    with open(out / "burn.jsonl", "a") as f:
        f.write(json.dumps(row) + "\n")
    if view is not None:
        view.budget(row)


def _write_status(out: Path, status: dict) -> None:
    """Write then rename: a killed keeper leaves a whole status.json for its successor."""
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / ".status.json.tmp"
    tmp.write_text(json.dumps(status, indent=2))
    os.replace(tmp, out / "status.json")


def _add_arguments(p) -> None:
    p.add_argument("--card", type=Path, required=True, help="the block's frozen card.toml")
    p.add_argument("--out", type=Path, required=True, help="folder for status.json")


def _run(cfg: HilConfig, args, stop) -> int:
    run_keeper(cfg, load_card(args.card), args.out, stop=stop)
    return 0


def main(argv: list[str] | None = None) -> int:
    return process_main("keeper", "The budget keeper of a block (started by `hil block run`).", _add_arguments,
                        _run, argv, log_name=lambda a: "keeper", usage_errors=(ConfigError,))


if __name__ == "__main__":
    sys.exit(main())
