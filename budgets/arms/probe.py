"""The calibration owner's bounded touch probe (system identification of the fixture pose).

The probe touches the fixture's four outer faces — known from its drawing, 2·L wide —
with the peg's side at capped speed, and stops each touch at a capped wrist force. From
what a real cell measures at each contact (the TCP pose from the arm's kinematics and
the wrist wrench), a least-squares fit gives the fixture pose; the estimate the camera
gave minus that pose is the calibration error, which `AdaptableCell.recalibrate`
subtracts from the estimates that follow. The simulator's truth is read only to score
the estimate's error before and after; the fit never sees it.

Geometry, in the estimated fixture frame (u, v), for a true frame offset by (a, b) and
turned by a small δ: the peg centre touching face ±x satisfies u ∓ (L + h) = a − δ·v,
touching face ±y satisfies v ∓ (L + h) = b + δ·u, h the peg's half side (its extent
h(cos δ + |sin δ|) once δ is known, which a second fit uses). Units: m, rad, N, s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hil.cell.layout import state_slice, wrist_force_n
from hil.cell.protocol import AdaptableCell
from hil.safety import SafetyLayer

__all__ = ["ProbeResult", "touch_probe", "TOUCHES"]

_POS = state_slice("tcp_pos")  # TCP position, world (m)
# (face axis, face sign, offset along the face in units of the half extent): two touches on
# each of +x and +y give the face direction, one on each opposite face the centre.
TOUCHES = (("x", +1, -0.5), ("x", +1, 0.5), ("x", -1, 0.0), ("y", +1, -0.5), ("y", +1, 0.5), ("y", -1, 0.0))
_STANDOFF_M = 0.008  # start of a touch outside the expected face (the calibration error is ~1 mm, 3σ 3 mm)
_OVERTRAVEL_M = 0.008  # past the expected face without contact: the touch missed
_BELOW_TOP_M = 0.012  # the peg tip's depth below the fixture top while touching
_ABOVE_TOP_M = 0.015  # transit height above the fixture top
_TRANSIT_M = 0.009  # per control step between touches (90 mm/s)
_MAX_STEPS = 400


@dataclass(frozen=True)
class ProbeResult:
    ok: bool
    reason: str  # why a probe failed ("" when ok)
    measured: tuple[float, float, float]  # fixture pose from the contacts (x m, y m, yaw rad), world
    correction: tuple[float, float, float]  # estimate − measured: the calibration error to subtract
    error_before_mm: float  # |estimate − truth| laterally (scored with the simulator's truth)
    error_after_mm: float  # |measured − truth|
    yaw_error_before_rad: float
    yaw_error_after_rad: float
    contacts: int
    steps: int
    cell_s: float  # cell time the probe took
    impulse_ns: float  # ∫|F| dt over the probe
    peak_force_n: float


class _Mover:
    """Drives the TCP to waypoints through Π_C, one control step at a time, metering it."""

    def __init__(self, env, cell: AdaptableCell, safety: SafetyLayer, period_s: float, yaw: float) -> None:
        self.env, self.cell, self.safety, self.period, self.yaw = env, cell, safety, period_s, yaw
        self.scale = cell.safety_context().scale_pos_m
        self.scale_yaw = cell.safety_context().scale_yaw_rad
        self.steps, self.impulse, self.peak = 0, 0.0, 0.0
        self.state = None

    def step(self, target: np.ndarray, max_step_m: float) -> np.ndarray:
        tcp = self.state[_POS].astype(np.float64)
        delta = target - tcp
        norm = float(np.linalg.norm(delta))
        if norm > max_step_m:
            delta *= max_step_m / norm
        dyaw = math.remainder(self.yaw - self.cell.tcp_yaw(), math.pi / 2)
        action = np.append(delta / self.scale, dyaw / self.scale_yaw).clip(-1.0, 1.0)
        sent = self.safety.project(action.astype(np.float32), self.cell.safety_context()).sent
        obs, *_ = self.env.step(sent.astype(np.float32))
        self.state = obs["state"]
        force = wrist_force_n(self.state)
        self.steps += 1
        self.impulse += force * self.period
        self.peak = max(self.peak, force)
        if self.steps > _MAX_STEPS:
            raise RuntimeError(f"probe exceeded {_MAX_STEPS} control steps")
        return self.state

    def move_to(self, target: np.ndarray, max_step_m: float, tol_m: float = 0.0007) -> None:
        for _ in range(60):
            if np.linalg.norm(self.state[_POS] - target) < tol_m:
                return
            self.step(target, max_step_m)

    def turn_to(self, yaw: float, hold: np.ndarray, tol_rad: float = 0.002) -> None:
        """Turn the gripper to `yaw` (rad, world) while holding the TCP at `hold` (m)."""
        self.yaw = yaw
        for _ in range(20):
            if abs(math.remainder(yaw - self.cell.tcp_yaw(), math.pi / 2)) < tol_rad:
                return
            self.step(hold, _TRANSIT_M)


def estimate_frame(cell: AdaptableCell):
    """(x, y, yaw) of the fixture estimate and its map (u, v, z) → world point (3,), m."""
    ex, ey, eyaw = cell.estimate
    c, s = math.cos(eyaw), math.sin(eyaw)
    return (ex, ey, eyaw), lambda u, v, z: np.array([ex + c * u - s * v, ey + s * u + c * v, z])


def _fit(points: list[tuple[str, int, float, float]], reach: float) -> np.ndarray:
    """(a, b, δ) from touches (axis, sign, u, v) in the estimated frame; see the module text."""
    rows, rhs = [], []
    for axis, sign, u, v in points:
        if axis == "x":
            rows.append([1.0, 0.0, -v])
            rhs.append(u - sign * reach)
        else:
            rows.append([0.0, 1.0, u])
            rhs.append(v - sign * reach)
    sol, *_ = np.linalg.lstsq(np.asarray(rows), np.asarray(rhs), rcond=None)
    return sol


def touch_probe(env, cell: AdaptableCell, safety: SafetyLayer, obs: dict, max_force_n: float = 4.0,
                max_speed_m_s: float = 0.01) -> ProbeResult:
    """Run the probe from the state an env reset left (`obs`); the arm ends above the fixture."""
    g = cell.geometry
    period = cell.safety_context().period_s
    (ex, ey, eyaw), to_world = estimate_frame(cell)
    c, s = math.cos(eyaw), math.sin(eyaw)
    top = g.hole_depth
    half = g.fixture_half_extent
    reach = half + g.peg_side / 2
    mover = _Mover(env, cell, safety, period, eyaw)
    mover.state = obs["state"]
    safety.reset()
    touch_step = max_speed_m_s * period
    points, contacts = [], 0
    try:
        for axis, sign, along in TOUCHES:
            n = np.array([1.0, 0.0]) if axis == "x" else np.array([0.0, 1.0])
            t = np.array([0.0, 1.0]) if axis == "x" else np.array([1.0, 0.0])
            start = sign * (reach + _STANDOFF_M) * n + along * half * t
            end = sign * (reach - _OVERTRAVEL_M) * n + along * half * t
            mover.move_to(to_world(*start, top + _ABOVE_TOP_M), _TRANSIT_M, tol_m=0.003)
            mover.move_to(to_world(*start, top - _BELOW_TOP_M), _TRANSIT_M, tol_m=0.001)
            hit = None
            for _ in range(int((_STANDOFF_M + _OVERTRAVEL_M) / touch_step) + 2):
                state = mover.step(to_world(*end, top - _BELOW_TOP_M), touch_step)
                if wrist_force_n(state) >= max_force_n:
                    hit = state[_POS].astype(np.float64)
                    break
            if hit is None:
                raise RuntimeError(f"touch on face {'+' if sign > 0 else '-'}{axis} found no contact")
            contacts += 1
            du, dv = hit[0] - ex, hit[1] - ey
            points.append((axis, sign, c * du + s * dv, -s * du + c * dv))
            mover.move_to(to_world(*start, top - _BELOW_TOP_M), _TRANSIT_M, tol_m=0.003)  # back off, then lift
            mover.move_to(to_world(*start, top + _ABOVE_TOP_M), _TRANSIT_M, tol_m=0.004)
    except RuntimeError as exc:
        return _result(cell, None, str(exc), contacts, mover)
    a, b, delta = _fit(points, reach)
    # The peg, square to the estimate, meets a face turned by δ with its corner: refit with that extent.
    a, b, delta = _fit(points, half + g.peg_side / 2 * (math.cos(delta) + abs(math.sin(delta))))
    measured = (ex + c * a - s * b, ey + s * a + c * b, eyaw + delta)
    return _result(cell, measured, "", contacts, mover)


def _result(cell: AdaptableCell, measured, reason: str, contacts: int, mover: _Mover) -> ProbeResult:
    est = cell.estimate
    truth = cell.params.fixture_pose
    before = math.hypot(est[0] - truth[0], est[1] - truth[1]) * 1000.0
    yaw_before = abs(math.remainder(est[2] - truth[2], math.pi / 2))
    if measured is None:
        return ProbeResult(False, reason, est, (0.0, 0.0, 0.0), before, before, yaw_before, yaw_before, contacts,
                           mover.steps, mover.steps * mover.period, mover.impulse, mover.peak)
    correction = tuple(e - m for e, m in zip(est, measured))
    after = math.hypot(measured[0] - truth[0], measured[1] - truth[1]) * 1000.0
    yaw_after = abs(math.remainder(measured[2] - truth[2], math.pi / 2))
    return ProbeResult(True, "", measured, correction, before, after, yaw_before, yaw_after, contacts,  # type: ignore[arg-type]
                       mover.steps, mover.steps * mover.period, mover.impulse, mover.peak)
