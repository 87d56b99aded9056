"""A per-cycle touch probe of the part in the gripper: how far it sits turned (yaw).

A part held turned by θ about the peg's axis reaches h(|cos(θ + φ)| + |sin(θ + φ)|) from
the gripper's axis towards a flat face met square, h the peg's half side, φ the gripper's
turn from square. Touching the same face (the fixture's outer +x face, known from its
drawing) at φ = +φ₀ and at φ = −φ₀, the two TCP positions at contact differ by

    d = e(+φ₀) − e(−φ₀) = 2h·sin θ·(cos φ₀ − sin φ₀)     for |θ| < φ₀,

and the fixture's own pose error cancels in d. So the part's turn in the world against the
gripper is asin(d / (2h(cos φ₀ − sin φ₀))). The tool's z axis points down, so the part's turn
about it (`CellParams.part_offset`, the convention reported here) is that with its sign flipped.
Measured from the TCP pose (the arm's kinematics) and the wrist force alone; the part's
true turn is read only to score the measurement. It assumes the part's centre on the
gripper's axis (a lateral offset turns with the gripper and would bias d). Units: m, rad.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hil.budgets.arms.probe import (_ABOVE_TOP_M, _BELOW_TOP_M, _OVERTRAVEL_M, _POS, _STANDOFF_M, _TRANSIT_M, _Mover,
                                    estimate_frame)
from hil.cell.layout import wrist_force_n
from hil.cell.protocol import AdaptableCell
from hil.safety import SafetyLayer

__all__ = ["PartProbeResult", "part_yaw_probe", "PROBE_TURN_RAD"]

PROBE_TURN_RAD = 0.25  # φ₀: beyond the largest turn the card's tolerance admits (0.12 rad)
_SETTLE_STEPS = 3  # control steps held at the touch's end, so the contact force settles before reading


@dataclass(frozen=True)
class PartProbeResult:
    ok: bool
    reason: str  # why the probe failed ("" when ok)
    measured_yaw_rad: float  # the part's turn about the tool's axis, from the two touches

    @property
    def correction(self) -> tuple[float, float, float]:
        """What `AdaptableCell.recalibrate` subtracts from the estimate so the skill squares the
        part instead of the gripper: the gripper goes to the hole's yaw plus the part's turn."""
        return (0.0, 0.0, -self.measured_yaw_rad if self.ok else 0.0)
    yaw_error_before_rad: float  # |true turn| (what the skill would insert with; scored with the truth)
    yaw_error_after_rad: float  # |measured − true|
    contacts: int
    steps: int
    cell_s: float
    impulse_ns: float
    peak_force_n: float


def part_yaw_probe(env, cell: AdaptableCell, safety: SafetyLayer, obs: dict, max_force_n: float = 4.0,
                   max_speed_m_s: float = 0.01) -> PartProbeResult:
    """Two touches of the fixture's +x face at gripper turns ±φ₀, from the state `obs` a reset left."""
    g = cell.geometry
    period = cell.safety_context().period_s
    (ex, ey, eyaw), to_world = estimate_frame(cell)
    c, s = math.cos(eyaw), math.sin(eyaw)
    top, h = g.hole_depth, g.peg_side / 2
    reach = g.fixture_half_extent + h * (math.cos(PROBE_TURN_RAD) + math.sin(PROBE_TURN_RAD))
    mover = _Mover(env, cell, safety, period, eyaw)
    mover.state = obs["state"]
    safety.reset()
    touch_step = max_speed_m_s * period
    reached, contacts = {}, 0
    try:
        for turn in (+PROBE_TURN_RAD, -PROBE_TURN_RAD):
            mover.yaw = eyaw + turn
            start, end = (reach + _STANDOFF_M, 0.0), (reach - _OVERTRAVEL_M, 0.0)
            mover.move_to(to_world(*start, top + _ABOVE_TOP_M), _TRANSIT_M, tol_m=0.003)
            mover.move_to(to_world(*start, top - _BELOW_TOP_M), _TRANSIT_M, tol_m=0.001)
            mover.turn_to(eyaw + turn, to_world(*start, top - _BELOW_TOP_M))  # settled before the touch
            hit = None
            for _ in range(int((_STANDOFF_M + _OVERTRAVEL_M) / touch_step) + 2):
                target = to_world(*end, top - _BELOW_TOP_M)
                state = mover.step(target, touch_step)
                if wrist_force_n(state) >= max_force_n:
                    held = state[_POS].astype(np.float64)
                    for _ in range(_SETTLE_STEPS):
                        state = mover.step(held, touch_step)
                    hit = state[_POS].astype(np.float64)
                    break
            if hit is None:
                raise RuntimeError(f"touch at turn {turn:+.2f} rad found no contact")
            contacts += 1
            reached[turn] = c * (hit[0] - ex) + s * (hit[1] - ey)  # u of the TCP at contact
            mover.move_to(to_world(*start, top - _BELOW_TOP_M), _TRANSIT_M, tol_m=0.003)
            mover.move_to(to_world(*start, top + _ABOVE_TOP_M), _TRANSIT_M, tol_m=0.004)
        mover.turn_to(eyaw, to_world(reach + _STANDOFF_M, 0.0, top + _ABOVE_TOP_M))  # square before the cycle goes on
    except RuntimeError as exc:
        return _result(cell, None, str(exc), contacts, mover)
    d = reached[+PROBE_TURN_RAD] - reached[-PROBE_TURN_RAD]
    ratio = d / (2 * h * (math.cos(PROBE_TURN_RAD) - math.sin(PROBE_TURN_RAD)))
    if abs(ratio) >= math.sin(PROBE_TURN_RAD):
        return _result(cell, None, f"the part's turn is beyond ±{PROBE_TURN_RAD} rad (d = {d * 1000:.2f} mm)",
                       contacts, mover)
    return _result(cell, -math.asin(ratio), "", contacts, mover)


def _result(cell, measured: float | None, reason: str, contacts: int, mover: _Mover) -> PartProbeResult:
    truth = float(getattr(cell, "part_offset", (0.0, 0.0, 0.0))[2])
    common = dict(contacts=contacts, steps=mover.steps, cell_s=mover.steps * mover.period,
                  impulse_ns=mover.impulse, peak_force_n=mover.peak)
    if measured is None:
        return PartProbeResult(False, reason, 0.0, abs(truth), abs(truth), **common)
    return PartProbeResult(True, "", measured, abs(truth), abs(measured - truth), **common)
