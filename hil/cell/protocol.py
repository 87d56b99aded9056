"""What the harness needs from a cell beyond Gymnasium, as one documented protocol.

In the spirit of dm_control's Physics/Task split: Gymnasium's `reset`/`step` is the
task; this protocol is the cell's physical side that the rest of the harness may
touch, and nothing else. Faults, reset procedures, the challenge-set generator, the
actor and the supervisor use only these methods, never a private attribute.

    SafetyCell   what Π_C and the actor need from any env (a generic env's adapter has it)
    Cell         the insertion cell: truth for supervisors and scoring, named state fields
                 (`hil.cell.layout`), and the perturbations faults and challenges apply

    AdaptableCell the cell's calibration and controller, for the cheaper arms: a measured
                 calibration correction, and controller gains with the instability fallback

`cell_of(env)` finds the protocol behind Gymnasium wrappers, or returns None.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["SafetyContext", "SafetyCell", "Cell", "AdaptableCell", "ViewableCell", "cell_of", "adaptable_cell_of",
           "safety_cell_of", "viewable_cell_of"]


@dataclass(frozen=True)
class SafetyContext:
    """What the projection Π_C needs to know about the arm right now."""

    tcp_pos: np.ndarray  # (3,) m
    q: np.ndarray  # (7,) rad
    jacobian: np.ndarray  # (6, 7) TCP Jacobian at the last linearization
    wrist_force_n: float
    scale_pos_m: float
    scale_yaw_rad: float
    period_s: float  # control period, s


@runtime_checkable
class SafetyCell(Protocol):
    def safety_context(self) -> SafetyContext:
        """The arm's state for Π_C, now."""

    def protective_stop(self, reason: str) -> None:
        """Latch a protective stop: the arm holds and the episode ends."""


@runtime_checkable
class Cell(SafetyCell, Protocol):
    """The insertion cell's contract (implemented by `InsertionCellEnv` and the tests' stand-in)."""

    params: object  # this episode's CellParams (clearance, fixture pose and estimate, ...)
    geometry: object  # CellGeometry: peg side, chamfer, hole depth (m)

    # -- truth and status (supervisors, detectors, scoring; never policies or rewards) --------
    def true_state(self) -> np.ndarray:
        """(STATE_DIM,) float32: the state with the fixture at its true pose."""

    @property
    def stopped(self) -> bool:
        """A protective stop is latched."""

    @property
    def stop_reason(self) -> str: ...

    def tcp_yaw(self) -> float:
        """TCP yaw in the world, rad."""

    @property
    def estimate(self) -> tuple[float, float, float]:
        """The fixture pose (x m, y m, yaw rad) the policy is being shown now."""

    @property
    def calibrated_estimate(self) -> tuple[float, float, float]:
        """The calibration epoch's estimate (what a touch probe would measure again)."""

    # -- perturbations (faults, challenge sets) ---------------------------------------------
    def shift_estimate(self, dx: float, dy: float = 0.0, dyaw: float = 0.0) -> None:
        """Move the estimate the policy sees (a calibration drift), m and rad."""

    def push_peg(self, force_n: tuple[float, float, float]) -> None:
        """An external force on the peg (world frame, N) until `clear_perturbations`."""

    def wedge_peg(self) -> None:
        """Close the hole onto the peg where it is (a jam); undone by the next reset."""

    def clear_perturbations(self) -> None:
        """Remove pushes and the jam's contact settings (the fixture itself resets with reset())."""

    @property
    def n_cameras(self) -> int: ...

    def shift_cameras(self, offsets_m: np.ndarray) -> None:
        """Move every camera by (n_cameras, 3) m from its nominal position."""

    def scale_lights(self, scale: float) -> None:
        """Diffuse light at `scale` × nominal (clipped to [0, 1])."""

    def recapture(self) -> dict[str, np.ndarray]:
        """Render the configured cameras now: camera → (H, W, 3) uint8 (copies)."""


@runtime_checkable
class AdaptableCell(Cell, Protocol):
    """A cell whose calibration and gains an engineering owner may change (never the policy)."""

    def recalibrate(self, correction: tuple[float, float, float]) -> None:
        """From the next reset on, subtract this measured calibration error (x m, y m, yaw rad)
        from the fixture estimate the policy sees; (0, 0, 0) restores the original calibration."""

    def set_gains(self, gains) -> bool:
        """Apply controller gains (a ControllerConfig) from the next control step; False, and
        nothing changes, while the instability fallback holds the approved gains."""

    @property
    def gains(self): ...

    @property
    def approved_gains(self):
        """The gains the cell was approved with: what the instability fallback restores."""

    @property
    def gain_fallback(self) -> str:
        """Why the fallback restored the approved gains this episode ("" when it did not)."""


@runtime_checkable
class ViewableCell(Protocol):
    """A cell that can show people what its cameras see, whatever the policy observes."""

    def render_views(self, names: tuple[str, ...], size: int) -> dict[str, np.ndarray]:
        """camera → (size, size, 3) uint8, from a renderer the policy's observation does not use."""

    def view_marks(self, names: tuple[str, ...], size: int) -> dict[str, dict[str, tuple[float, float]]]:
        """camera → {"estimate": (u, v), "tcp": (u, v)}: the calibration's hole estimate and the
        tool point in that camera's image, pixels (u right, v down)."""


def viewable_cell_of(env) -> ViewableCell | None:
    for candidate in (env, getattr(env, "unwrapped", None)):
        if candidate is not None and isinstance(candidate, ViewableCell):
            return candidate
    return None


def cell_of(env) -> Cell | None:
    """The Cell behind an env and its wrappers, or None for an env without one."""
    for candidate in (env, getattr(env, "unwrapped", None)):
        if candidate is not None and isinstance(candidate, Cell):
            return candidate
    return None


def adaptable_cell_of(env) -> AdaptableCell | None:
    for candidate in (env, getattr(env, "unwrapped", None)):
        if candidate is not None and isinstance(candidate, AdaptableCell):
            return candidate
    return None


def safety_cell_of(env) -> SafetyCell:
    """The SafetyCell of an env (the env itself for an adapter, else what it wraps)."""
    for candidate in (env, getattr(env, "unwrapped", None)):
        if candidate is not None and isinstance(candidate, SafetyCell):
            return candidate
    raise TypeError(f"{type(env).__name__} offers no safety_context()/protective_stop(): wrap it in "
                    "hil.actors.generic.GenericEnvAdapter")
