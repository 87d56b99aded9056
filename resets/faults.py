"""Fault injection in the cell and the detectors that turn observables into reset states.

Each fault changes the simulation physically (or the data path, for cameras and the
reward), and a detector that sees only what a real cell's controller and monitors
would see decides the reset state:

    jam               the peg wedges 3 mm in (the hole closes on it)   → force high, no depth progress
    force_spike       a 250 N push on the peg for one step        → Π_C protective stop
    camera_freeze     black frames (frozen state without cameras) → frame / state monitor

The frame monitor also catches, whatever caused them, frames of the wrong shape and frozen
frames (the same image for `FROZEN_FRAME_STEPS` steps while the robot moved): an image
policy never learns from such an episode (it ends, and its transitions are quarantined).
    calibration_drift fixture estimate shifted 3 mm mid-episode   → calibration probe at episode end
    reward_ambiguity  the episode's reward label is ambiguous      → reward-ambiguity state
"""

from __future__ import annotations

import math

import numpy as np

from hil.cell.layout import DEPTH, wrist_force_n
from hil.cell.protocol import Cell
from hil.config import ResetConfig

__all__ = ["FAULTS", "FaultInjector", "FAULT_STATE"]

FAULTS = ("jam", "force_spike", "camera_freeze", "calibration_drift", "reward_ambiguity")
FAULT_STATE = {"jam": "jam", "force_spike": "protective_stop", "camera_freeze": "camera_fault",
               "calibration_drift": "camera_fault", "reward_ambiguity": "reward_ambiguity"}


class FaultInjector:
    """One per actor. `begin(episode)` draws this episode's fault; `after_step(...)` applies
    its physical effect and runs the detectors; `detected` names the reset state found.
    It acts on the cell only through `hil.cell.protocol.Cell`."""

    FROZEN_FRAME_STEPS = 3

    def __init__(self, cfg: ResetConfig, rng: np.random.Generator, frame_shape: tuple[int, ...] | None = None) -> None:
        self.cfg, self.rng = cfg, rng
        self.frame_shape = frame_shape  # (H, W, 3) the cameras are configured for; None = not checked
        self.schedule: dict[int, str] = {}
        for item in cfg.schedule:
            ep, _, name = item.partition(":")
            if name not in FAULTS or not ep.strip().isdigit():
                raise ValueError(f"resets.schedule entry {item!r}: expected 'episode:fault', fault in {FAULTS}")
            self.schedule[int(ep)] = name
        self.active: str | None = None
        self.detected: str | None = None
        self.reason = ""
        self.injected: dict[str, int] = {}
        self._applied = False
        self._stuck_steps = 0
        self._last_dz = math.inf
        self._last_state: np.ndarray | None = None

    def begin(self, episode: int, cell: Cell) -> None:
        cell.clear_perturbations()
        self.detected, self.reason, self._applied, self._stuck_steps = None, "", False, 0
        self._last_dz, self._last_state = math.inf, None
        self._last_frames: dict | None = None
        self._same_frames = 0
        self.active = self.schedule.get(episode)
        if self.active is None:
            rates = self.cfg.faults
            for name in FAULTS:
                if self.rng.random() < getattr(rates, name):
                    self.active = name
                    break
        if self.active is not None:
            self.injected[self.active] = self.injected.get(self.active, 0) + 1

    def before_step(self, t: int, cell: Cell) -> None:
        """Apply the fault's physical push before the step that should feel it (one step long)."""
        cell.push_peg((0.0, 0.0, 0.0))
        if self.active == "force_spike" and not self._applied and t >= 8:
            cell.push_peg((250.0, 0.0, 0.0))
            self._applied = True

    def after_step(self, t: int, cell: Cell, obs: dict) -> dict:
        """Returns the observation as the actor receives it (cameras may be faulted)."""
        dz = float(cell.true_state()[DEPTH])
        if self.active == "jam" and not self._applied and dz < -0.003:
            cell.wedge_peg()  # the hole closes onto the peg; the next env.reset restores the fixture
            self._applied = True
        if self.active == "calibration_drift" and not self._applied and t >= 5:
            cell.shift_estimate(0.003)
            self._applied = True
        if self.active == "camera_freeze" and t >= 6:
            if any(k != "state" for k in obs):
                obs = {k: (np.zeros_like(v) if k != "state" else v) for k, v in obs.items()}
            elif self._last_state is not None:
                obs = {**obs, "state": self._last_state.copy()}
        self._detect(cell, obs, dz)
        self._last_state = obs["state"].copy()
        return obs

    def _detect(self, cell: Cell, obs: dict, dz: float) -> None:
        if self.detected:
            return
        c = self.cfg
        force = wrist_force_n(obs["state"])
        if cell.stopped:
            self.detected, self.reason = "protective_stop", f"controller: {cell.stop_reason}"
            return
        inside = dz < -0.002
        progress = self._last_dz - dz
        self._last_dz = min(self._last_dz, dz)
        self._stuck_steps = self._stuck_steps + 1 if inside and force > c.jam_force_n and progress < 0.0002 else 0
        if self._stuck_steps >= c.jam_steps:
            self.detected, self.reason = "jam", f"force {force:.0f} N with no depth progress for {c.jam_steps} steps"
            return
        frames = {k: v for k, v in obs.items() if k != "state"}
        wrong = [k for k, f in frames.items() if self.frame_shape is not None and tuple(f.shape) != self.frame_shape]
        if wrong:
            self.detected, self.reason = "camera_fault", (f"{wrong[0]} frame {tuple(frames[wrong[0]].shape)} is not "
                                                          f"{self.frame_shape}")
        elif frames and any(int(f.max()) == 0 for f in frames.values()):
            self.detected, self.reason = "camera_fault", "black frames"
        elif self._last_state is not None and np.array_equal(obs["state"], self._last_state):
            self.detected, self.reason = "camera_fault", "observation frozen"
        elif self._frozen(frames, obs["state"]):
            self.detected, self.reason = "camera_fault", f"frozen frames ({self.FROZEN_FRAME_STEPS} steps unchanged)"

    def _frozen(self, frames: dict, state: np.ndarray) -> bool:
        """The same frames step after step while the robot moves (> 0.1 mm a step)."""
        last, self._last_frames = self._last_frames, {k: v.copy() for k, v in frames.items()}
        if not frames or last is None or self._last_state is None:
            return False
        moved = float(np.abs(state[:3] - self._last_state[:3]).max()) > 1e-4
        same = all(k in last and np.array_equal(v, last[k]) for k, v in frames.items())
        self._same_frames = self._same_frames + 1 if (same and moved) else 0
        return self._same_frames >= self.FROZEN_FRAME_STEPS

    def probe(self, cell: Cell) -> bool:
        """The calibration probe: touch the fixture, compare with the estimate (True = pass)."""
        # In sim the probe's measurement is the epoch's calibration; a drift is the distance
        # of the estimate in use from it.
        est = np.array(cell.estimate[:2])
        epoch = np.array(cell.calibrated_estimate[:2])
        ok = float(np.linalg.norm(est - epoch)) <= self.cfg.probe_tolerance_m
        if not ok and not self.detected:
            self.detected, self.reason = "camera_fault", "calibration probe: fixture estimate drifted"
        return ok

    def episode_end(self, cell: Cell) -> None:
        if not self.detected:
            self.probe(cell)
        if self.active == "reward_ambiguity" and not self.detected:
            self.detected, self.reason = "reward_ambiguity", "ambiguous reward label (injected)"
        cell.clear_perturbations()
