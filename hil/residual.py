"""The residual maths, once: what a residual policy sees and how its δa composes.

    proposal = a_base + α(phase) · δa          (compose)
    δa       = clip((a − a_base) / α, −1, 1)   (residual_equivalent; 0 where α = 0)

A residual policy's observation is state ⊕ base action (4) ⊕ phase one-hot (4),
optionally ⊕ the episode clock t / horizon. The actor, the learner's demo loader and
the supervisor's labels all use these functions, so they cannot drift apart.
"""

from __future__ import annotations

import numpy as np

__all__ = ["PHASES", "phase_index", "alpha_at", "phase_one_hot", "residual_features", "compose_residual", "residual_equivalent"]

PHASES = ("approach", "align", "descend", "insert")  # the nominal skill's phases, in order


def phase_index(name: str) -> int:
    """The phase index of a recorded phase name; the skill's spiral "search" is part of insert."""
    if name == "search":
        return PHASES.index("insert")
    return PHASES.index(name) if name in PHASES else -1


def alpha_at(alpha: tuple[float, ...], phase_index: int) -> float:
    """α for a phase index; outside the table (no phase, a later phase) the last entry."""
    return float(alpha[phase_index] if 0 <= phase_index < len(alpha) else alpha[-1])


def phase_one_hot(index: int) -> np.ndarray:
    """(len(PHASES),) float32; all zero for an index outside the phases."""
    v = np.zeros(len(PHASES), np.float32)
    if 0 <= index < len(PHASES):
        v[index] = 1.0
    return v


def residual_features(state: np.ndarray, base_action: np.ndarray, phase_index: int,
                      clock: float | None = None) -> np.ndarray:
    """state (S,) ⊕ base (4,) ⊕ phase one-hot (4,) [⊕ clock (1,)] as float32."""
    parts = [np.asarray(state, np.float32), np.asarray(base_action, np.float32), phase_one_hot(phase_index)]
    if clock is not None:
        parts.append(np.array([clock], np.float32))
    return np.concatenate(parts, dtype=np.float32)


def compose_residual(base_action: np.ndarray, delta: np.ndarray, alpha: float) -> np.ndarray:
    """a_base + α·δa, float32 (4,). With δa = 0 this is a_base exactly."""
    return (base_action + np.float32(alpha) * np.asarray(delta, np.float32)).astype(np.float32)


def residual_equivalent(action: np.ndarray, base_action: np.ndarray, alpha: float) -> np.ndarray:
    """δa in the learner's action space that composes to `action` (clipped to [-1, 1]).
    Where α = 0 the residual has no effect, so its label is zero, not (a − a_base) / 0."""
    diff = np.asarray(action) - np.asarray(base_action)  # in the inputs' precision, as recorded
    if alpha <= 0.0:
        return np.zeros(diff.shape, np.float32)
    return np.clip(diff / alpha, -1.0, 1.0).astype(np.float32)
