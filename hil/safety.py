"""The safety projection Π_C, outside every policy.

`SafetyLayer.project` takes a proposed normalized action (4,) = (x, y, z, yaw) and
returns a `Projection`: the action actually sent, the projection delta and the
saturation flags, so every change is on the record. In order of authority:

1. reject: wrong shape, NaN/inf, or older than the deadline → hold (zero action);
2. protective stop: wrist force over the limit → latched; hold until `clear_stop`;
3. box [-1, 1] per component;
4. per-step rate limit |a_t − a_{t−1}| ≤ max_rate;
5. workspace box on the TCP position the action would command;
6. joint limits: the action is scaled towards zero so that the first-order joint
   motion J⁺·Δx keeps every joint `joint_margin_rad` inside its position limits
   and its mean speed over the control period under the Panda's velocity limits.
Later steps outrank earlier ones: when a position limit (5, 6) undoes the rate
limit, `rate_yielded` says so.

A software clamp is not a certified safety function: the arm's own reflex, the
E-stop and the watchdog stay separate (later issues).
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hil.cell.model import PANDA_Q_MAX, PANDA_Q_MIN, PANDA_QD_MAX
from hil.config import SafetyConfig

__all__ = ["SaturationFlags", "Projection", "SafetyLayer", "ArmState"]


@dataclass(frozen=True)
class SaturationFlags:
    rejected_shape: bool = False
    rejected_nonfinite: bool = False
    rejected_stale: bool = False
    protective_stop: bool = False
    box: bool = False
    joint_margin: bool = False
    joint_speed: bool = False
    workspace: bool = False
    rate: bool = False
    rate_yielded: bool = False  # rate limit overridden by a position limit

    @property
    def rejected(self) -> bool:
        return self.rejected_shape or self.rejected_nonfinite or self.rejected_stale

    def names(self) -> tuple[str, ...]:
        return tuple(k for k, v in self.__dict__.items() if v)


@dataclass(frozen=True)
class Projection:
    proposal: np.ndarray  # (4,) as proposed (zeros when the shape was wrong)
    sent: np.ndarray  # (4,) what goes to the controller
    delta: np.ndarray  # (4,) sent − proposal (0 where the proposal was not finite)
    flags: SaturationFlags
    age_s: float  # age of the proposal at projection time (0 when unstamped)

    @property
    def changed(self) -> bool:
        return bool(self.flags.names())


class ArmState:
    """Protocol-like view Π_C needs; `hil.cell.env.SafetyContext` satisfies it."""

    tcp_pos: np.ndarray  # (3,) m
    q: np.ndarray  # (7,) rad
    jacobian: np.ndarray  # (6, 7)
    wrist_force_n: float
    scale_pos_m: float
    scale_yaw_rad: float
    period_s: float  # control period, s


class SafetyLayer:
    """Π_C for an action of `act_dim` components. Without an arm model (`arm=None`, e.g. a
    plain Gymnasium env) only rejection, the box and the rate limit apply."""

    def __init__(self, cfg: SafetyConfig, clock: Callable[[], float] = time.monotonic, act_dim: int = 4) -> None:
        self.cfg = cfg
        self.act_dim = act_dim
        self._clock = clock
        self._lo = np.asarray(cfg.workspace_lo, dtype=float)
        self._hi = np.asarray(cfg.workspace_hi, dtype=float)
        self._q_lo = PANDA_Q_MIN + cfg.joint_margin_rad
        self._q_hi = PANDA_Q_MAX - cfg.joint_margin_rad
        self.counts: Counter[str] = Counter()  # flag name → how often it fired
        self.stopped = False
        self.stop_reason = ""
        self._prev = np.zeros(act_dim)

    def reset(self) -> None:
        """New episode: the rate limit restarts from rest. A latched stop stays latched."""
        self._prev = np.zeros(self.act_dim)

    def clear_stop(self) -> None:
        """The documented protective-stop recovery (reset owner) clears the latch."""
        self.stopped = False
        self.stop_reason = ""

    def project(self, action, arm: ArmState | None, stamp: float | None = None,
                age_s: float | None = None) -> Projection:
        """`stamp`: when the proposal's observation was taken (this layer's clock), or `age_s`:
        its age as the caller measured it (observation to send, s). Either may be omitted."""
        flags: dict[str, bool] = {}
        age = age_s if age_s is not None else 0.0 if stamp is None else self._clock() - stamp
        stamp = stamp if age_s is None else 0.0
        raw = np.asarray(action, dtype=np.float64) if _is_numeric(action) else np.zeros(0)
        if raw.size != self.act_dim:
            flags["rejected_shape"] = True
            proposal = np.zeros(self.act_dim)
        else:
            proposal = raw.reshape(self.act_dim).copy()
            if not np.all(np.isfinite(proposal)):
                flags["rejected_nonfinite"] = True
            elif stamp is not None and age > self.cfg.deadline_s:
                flags["rejected_stale"] = True
        if arm is not None and arm.wrist_force_n > self.cfg.force_limit_n and not self.stopped:
            self.stopped = True
            self.stop_reason = f"Π_C: wrist force {arm.wrist_force_n:.0f} N > {self.cfg.force_limit_n:.0f} N"
        if self.stopped:
            flags["protective_stop"] = True
        if flags:
            sent = np.zeros(self.act_dim)  # hold: the impedance target stays where it is
        else:
            sent = self._limit(proposal, arm, flags)
        self._prev = sent
        for name in flags:
            self.counts[name] += 1
        finite = np.isfinite(proposal)
        delta = np.where(finite, sent - np.where(finite, proposal, 0.0), 0.0)
        return Projection(proposal, sent, delta, SaturationFlags(**flags), age)

    def _limit(self, a: np.ndarray, arm: ArmState, flags: dict[str, bool]) -> np.ndarray:
        out = np.clip(a, -1.0, 1.0)
        if np.any(out != a):
            flags["box"] = True
        rated = np.clip(out, self._prev - self.cfg.max_rate, self._prev + self.cfg.max_rate)
        if np.any(rated != out):
            flags["rate"] = True
        out = rated
        if arm is None:
            return out
        # Workspace: the commanded TCP position stays inside the box (or moves towards it).
        ws_lo = np.clip((self._lo - arm.tcp_pos) / arm.scale_pos_m, -1.0, 1.0)
        ws_hi = np.maximum(np.clip((self._hi - arm.tcp_pos) / arm.scale_pos_m, -1.0, 1.0), ws_lo)
        xyz = np.clip(out[:3], ws_lo, ws_hi)
        if np.any(xyz != out[:3]):
            flags["workspace"] = True
            out = np.concatenate([xyz, out[3:]])
        # Joint margin: shrink the whole action until J⁺Δx keeps every joint inside. Scaling
        # towards zero keeps the workspace limit (zero motion is inside it when the TCP is).
        task = np.array([out[0] * arm.scale_pos_m, out[1] * arm.scale_pos_m, out[2] * arm.scale_pos_m,
                         0.0, 0.0, out[3] * arm.scale_yaw_rad])
        dq = np.linalg.pinv(arm.jacobian) @ task
        q_next = arm.q + dq
        scale = 1.0
        for j in range(dq.size):
            if abs(dq[j]) < 1e-12:  # no motion of this joint (and no overflow dividing by it)
                continue
            if q_next[j] > self._q_hi[j] and dq[j] > 0:
                scale = min(scale, max(0.0, (self._q_hi[j] - arm.q[j]) / dq[j]))
            elif q_next[j] < self._q_lo[j] and dq[j] < 0:
                scale = min(scale, max(0.0, (self._q_lo[j] - arm.q[j]) / dq[j]))
        if scale < 1.0:
            flags["joint_margin"] = True
        speed = np.abs(dq * scale) / arm.period_s
        over = float(np.max(speed / PANDA_QD_MAX))
        if over > 1.0:
            flags["joint_speed"] = True
            scale /= over
        if scale < 1.0:
            out = out * scale
        if np.any(np.abs(out - self._prev) > self.cfg.max_rate + 1e-12):
            flags["rate_yielded"] = True  # a position limit outranked smoothness
        return out


def _is_numeric(action) -> bool:
    try:
        np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError):
        return False
    return True
