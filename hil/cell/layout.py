"""The cell's state vector, by name: the one place its indices are written.

Importing this costs nothing (no MuJoCo): actors, supervisors, resets and rewards
read fields through these slices instead of writing indices by hand.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["STATE_LAYOUT", "STATE_DIM", "state_slice", "FORCE", "FIXTURE_ESTIMATE", "TCP_IN_FIXTURE",
           "DEPTH", "wrist_force_n"]

STATE_LAYOUT: tuple[tuple[str, int], ...] = (
    ("tcp_pos", 3),  # m, world
    ("tcp_rotvec", 3),  # rad, rotation from "peg straight down, yaw 0" (z ≈ yaw)
    ("tcp_linvel", 3),  # m/s
    ("tcp_angvel", 3),  # rad/s
    ("wrench", 6),  # N, N·m in the tool frame, tared at reset
    ("fixture_estimate", 3),  # x, y (m), yaw (rad): calibrated estimate, not truth
    ("tcp_in_fixture", 4),  # dx, dy, dz (m) in the estimated fixture frame, dyaw (rad)
)
STATE_DIM = sum(n for _, n in STATE_LAYOUT)


def state_slice(name: str) -> slice:
    """Index range of one named field of the state vector."""
    start = 0
    for field_name, n in STATE_LAYOUT:
        if field_name == name:
            return slice(start, start + n)
        start += n
    raise KeyError(name)


_WRENCH = state_slice("wrench")
FORCE = slice(_WRENCH.start, _WRENCH.start + 3)  # wrist force (3,) N, tool frame
FIXTURE_ESTIMATE = state_slice("fixture_estimate")  # (x m, y m, yaw rad)
TCP_IN_FIXTURE = state_slice("tcp_in_fixture")  # (dx m, dy m, dz m, dyaw rad)
DEPTH = TCP_IN_FIXTURE.start + 2  # dz: TCP height over the hole mouth, m (negative inside)


def wrist_force_n(state: np.ndarray) -> float:
    """|wrist force| in N of a state vector (0.0 for a vector without the cell's layout)."""
    if state.shape[0] < FORCE.stop:
        return 0.0
    fx, fy, fz = (float(v) for v in state[FORCE])
    return math.sqrt(fx * fx + fy * fy + fz * fz)
