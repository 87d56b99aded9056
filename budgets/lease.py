"""Metering by lease: how many steps the keeper lets an actor run ahead of its meters.

An actor may charge tick t only while t ≤ its lease (an absolute tick). The keeper extends a
lease to metered + k, where k is chosen so that even if every actor spends every leased step
at the worst per-step increment of every meter, no meter passes its limit:

    k = ⌊(limit_m − used_m − reserve_m·N − Σ_b outstanding_b·w_m) / (N·w_m)⌋  over meters m

with w_m the worst increment per control step (derived from the card's meters and Π_C below),
N the block's planned actors, outstanding_b the leased steps actor b has not charged yet, and
reserve_m what one charge can carry from steps before the lease (a takeover's time is charged
at its handback). k is at most `block.lease_max_steps`. Where it comes out below 1 (near a
limit) the lease is one step past the meters — the rule every block had before leases — but
only while no other actor holds leased steps; otherwise the actor waits for theirs to be
charged. So far from a limit an actor runs up to lease_max_steps steps without a round trip;
near one, leases shrink to single steps, and no actor runs more than one step past a halt.

A lease is never taken back: the keeper only extends it. A lost grant costs the actor a wait
(it resends its last charge), never an unmetered step.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from hil.config import HilConfig

__all__ = ["StepBounds", "step_bounds", "lease_steps"]


@dataclass(frozen=True)
class StepBounds:
    """Worst-case increment of each meter per control step (`per_step`, meter units) and per
    actor what one charge can bring from before a lease (`reserve`)."""

    per_step: Mapping[str, float]
    reserve: Mapping[str, float]


def step_bounds(cfg: HilConfig) -> StepBounds:
    """The worst a control step can add to each meter, from the cell and Π_C:
    - env_steps, episodes, contact_cycles, peak_force_events, takeovers, protective_stops: one
      (a step can start an episode, touch, spike, be taken over, stop);
    - force_impulse_ns: the arm's own force reflex × the control period (Π_C stops at its
      force limit; the hardware reflex bounds what one step can carry past it);
    - reset_minutes: the longest reset (a step can end an episode, every reset follows one);
    - each human role's budget: supervision a step's period; correction a step's period and a
      takeover's overhead, with one episode of takeover time in reserve (charged at the
      handback); reset the longest person time of a reset and its review; labeling the longest
      adjudication and its review. human_minutes, the sum."""
    period = 1.0 / cfg.cell.control_hz
    r = cfg.resets
    reset_human_s = max(r.manual_reset_s[1], r.jam_inspect_s[1], r.pstop_recovery_s[1]) + r.review_s
    labeling_s = r.adjudication_s[1] + r.review_s
    longest_reset_s = max(r.auto_reset_s + r.manual_reset_s[1], r.jam_inspect_s[1], r.pstop_recovery_s[1],
                          r.probe_s, r.adjudication_s[1]) + r.review_s
    correction_s = period + cfg.operator.takeover_overhead_s
    ones = ("env_steps", "episodes", "contact_cycles", "peak_force_events", "takeovers", "protective_stops")
    per_step = {m: 1.0 for m in ones}
    per_step["force_impulse_ns"] = cfg.cell.hardware_force_limit_n * period
    per_step["reset_minutes"] = longest_reset_s / 60.0
    # Each human role's budget by what that role can be charged in one step (a reset charges the
    # reset role, never supervision); the total by the sum.
    roles = {"supervision": period, "correction": correction_s, "reset": reset_human_s, "labeling": labeling_s}
    per_step |= {f"human_minutes.{role}": s / 60.0 for role, s in roles.items()}
    per_step["human_minutes"] = sum(roles.values()) / 60.0
    episode_min = cfg.cell.max_episode_steps * period / 60.0  # a takeover's time, charged at its handback
    return StepBounds(per_step, {"human_minutes": episode_min, "human_minutes.correction": episode_min})


def lease_steps(meters: Iterable[tuple[str, float, float]], bounds: StepBounds, outstanding: int, actors: int,
                max_steps: int, others_hold: bool | None = None) -> int:
    """Steps (0 … max_steps) one actor may now run ahead of its meters. `meters` holds
    (meter, used, limit); a role's human budget ("human_minutes.reset") has its own bound, or
    else human_minutes'. `outstanding` is the other actors' leased steps not yet charged (one for each that
    has not charged yet); `actors` the block's planned actors; `others_hold` whether another
    actor holds granted steps (default: outstanding > 0).

    Where the room left cannot cover a step for every actor, the lease is one step if no
    other actor holds one (the rule before leases), else none for now: the others' leased
    steps come first, so no actor can spend the room another actor's lease was sized on."""
    k = max_steps
    n = max(1, actors)
    for meter, used, limit in meters:
        w = bounds.per_step.get(meter, bounds.per_step.get(meter.split(".", 1)[0], 0.0))
        if w <= 0:
            continue
        room = limit - used - bounds.reserve.get(meter, 0.0) * n - outstanding * w
        k = min(k, int(room // (n * w)) if room > 0 else 0)
    if k >= 1:
        return min(k, max_steps)
    return 0 if (outstanding > 0 if others_hold is None else others_hold) else 1
