"""A stand-in cell for tests: a point peg over a square hole, with no MuJoCo, that
implements the same `hil.cell.protocol.Cell` contract as the insertion cell.

Faults, reset procedures and the actor's hooks run against it unchanged; any module that
reached past the protocol into a cell's private state would fail here with AttributeError.
Kinematics: the TCP moves by action × 10 mm (yaw × 0.05 rad) per step; below the hole top
and off the hole the peg presses on the fixture (force ∝ depth); in the hole it descends.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from hil.cell.layout import FIXTURE_ESTIMATE, FORCE, STATE_DIM, TCP_IN_FIXTURE
from hil.cell.protocol import SafetyContext
from hil.cell.reward_terms import RewardTerms
from hil.evaluator import Verdict
from hil.safety import PANDA_Q_MAX, PANDA_Q_MIN

__all__ = ["StandInCell", "StandInParams"]


@dataclass(frozen=True)
class StandInParams:
    slice: str = "nominal"
    clearance: float = 0.001
    fixture_pose: tuple[float, float, float] = (0.5, 0.0, 0.0)
    calibration_error: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def fixture_estimate(self) -> tuple[float, float, float]:
        return tuple(p + e for p, e in zip(self.fixture_pose, self.calibration_error))  # type: ignore[return-value]


@dataclass(frozen=True)
class StandInGeometry:
    peg_side: float = 0.02
    chamfer: float = 0.0012
    hole_depth: float = 0.05  # z of the hole's mouth, m


@dataclass(frozen=True)
class _Record:
    step: int
    reward_terms: RewardTerms
    verdict: Verdict
    force_n: float


class StandInCell(gym.Env):
    """The Cell protocol over a point peg; `calls` lists the perturbations it received."""

    def __init__(self, max_episode_steps: int = 40, start_offset_m: float = 0.0, start_height_m: float = 0.02) -> None:
        self.cfg = type("Cfg", (), {"control_hz": 10.0, "max_episode_steps": max_episode_steps})()
        self.params: StandInParams | None = None
        self.geometry = StandInGeometry()
        self.action_space = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
        self.observation_space = gym.spaces.Dict({"state": gym.spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32)})
        self.start_offset_m, self.start_height_m = start_offset_m, start_height_m
        self.calls: list[str] = []
        self._tcp, self._yaw, self._push = np.zeros(3), 0.0, np.zeros(3)
        self._estimate, self._stopped, self._reason, self._wedged, self._t = (0.0, 0.0, 0.0), False, "", False, 0

    # -- Gymnasium -----------------------------------------------------------------------------
    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.params = StandInParams()
        hx, hy, _ = self.params.fixture_pose
        self._tcp = np.array([hx + self.start_offset_m, hy, self.geometry.hole_depth + self.start_height_m])
        self._yaw, self._stopped, self._reason, self._wedged, self._t = 0.0, False, "", False, 0
        self._estimate = self.params.fixture_estimate
        return {"state": self._state(self._estimate)}, {}

    def step(self, action):
        a = np.clip(np.asarray(action, float), -1, 1)
        if not (self._stopped or self._wedged):
            self._tcp = self._tcp + a[:3] * 0.01 + self._push * 1e-5
            self._yaw += float(a[3]) * 0.05
        dx, dy, dz = self._relative(self.params.fixture_pose)
        in_hole = max(abs(dx), abs(dy)) < self.params.clearance / 2 + self.geometry.chamfer
        if dz < 0 and not in_hole:
            self._tcp[2] = self.geometry.hole_depth  # the fixture top holds the peg
        self._t += 1
        success = in_hole and dz < -0.004 and not self._stopped
        force = float(np.linalg.norm(self._push)) + (30.0 if dz <= 0 and not in_hole and a[2] < 0 else 0.0)
        self._force = force
        terms = RewardTerms(0.0, 0.0, float(success), 0.0, 0.0, 0.0, 0.0, float(success))
        verdict = Verdict(success, -dz, math.hypot(dx, dy), self._yaw, self._stopped,
                          "inserted" if success else "not inserted")
        truncated = not success and self._t >= self.cfg.max_episode_steps
        return ({"state": self._state(self._estimate)}, float(success), bool(success or self._stopped), truncated,
                {"is_success": success, "record": _Record(self._t, terms, verdict, force)})

    # -- the Cell protocol ---------------------------------------------------------------------
    def true_state(self) -> np.ndarray:
        return self._state(self.params.fixture_pose)

    def safety_context(self) -> SafetyContext:
        return SafetyContext(self._tcp.copy(), (PANDA_Q_MIN + PANDA_Q_MAX) / 2, np.eye(6, 7),
                             getattr(self, "_force", 0.0), 0.01, 0.05, 0.1)

    def protective_stop(self, reason: str) -> None:
        self._stopped, self._reason = True, reason

    @property
    def stopped(self) -> bool:
        return self._stopped

    @property
    def stop_reason(self) -> str:
        return self._reason

    def tcp_yaw(self) -> float:
        return self._yaw

    @property
    def estimate(self) -> tuple[float, float, float]:
        return self._estimate

    @property
    def calibrated_estimate(self) -> tuple[float, float, float]:
        return self.params.fixture_estimate if self.params else self._estimate

    def shift_estimate(self, dx: float, dy: float = 0.0, dyaw: float = 0.0) -> None:
        self.calls.append("shift_estimate")
        x, y, yaw = self._estimate
        self._estimate = (x + dx, y + dy, yaw + dyaw)

    def push_peg(self, force_n) -> None:
        if any(force_n):
            self.calls.append("push_peg")
        self._push = np.asarray(force_n, float)

    def wedge_peg(self) -> None:
        self.calls.append("wedge_peg")
        self._wedged = True

    def clear_perturbations(self) -> None:
        self._push = np.zeros(3)

    @property
    def n_cameras(self) -> int:
        return 0

    def shift_cameras(self, offsets_m) -> None:
        self.calls.append("shift_cameras")

    def scale_lights(self, scale: float) -> None:
        self.calls.append("scale_lights")

    def recapture(self) -> dict:
        return {}

    # -- internals -----------------------------------------------------------------------------
    def _relative(self, pose) -> tuple[float, float, float]:
        return (float(self._tcp[0] - pose[0]), float(self._tcp[1] - pose[1]),
                float(self._tcp[2] - self.geometry.hole_depth))

    def _state(self, pose) -> np.ndarray:
        s = np.zeros(STATE_DIM, np.float32)
        s[0:3] = self._tcp
        s[FORCE] = self._push if any(self._push) else (0.0, 0.0, getattr(self, "_force", 0.0))
        s[FIXTURE_ESTIMATE] = pose
        dx, dy, dz = self._relative(pose)
        s[TCP_IN_FIXTURE] = (dx, dy, dz, self._yaw - pose[2])
        return s
