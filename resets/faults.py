"""Fault injection in the cell and the detectors that turn observables into reset states.

Each fault changes the simulation physically (or the data path, for cameras and the
reward), and a detector that sees only what a real cell's controller and monitors
would see decides the reset state:

    jam               the peg wedges 3 mm in (the hole closes on it)   → force high, no depth progress
    force_spike       a 250 N push on the peg for one step        → Π_C protective stop
    camera_freeze     black frames (frozen state without cameras) → frame / state monitor
    calibration_drift fixture estimate shifted 3 mm mid-episode   → calibration probe at episode end
    reward_ambiguity  the episode's reward label is ambiguous      → reward-ambiguity state
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from hil.config import ResetConfig

__all__ = ["FAULTS", "FaultInjector", "FAULT_STATE"]

FAULTS = ("jam", "force_spike", "camera_freeze", "calibration_drift", "reward_ambiguity")
FAULT_STATE = {"jam": "jam", "force_spike": "protective_stop", "camera_freeze": "camera_fault",
               "calibration_drift": "camera_fault", "reward_ambiguity": "reward_ambiguity"}


class FaultInjector:
    """One per actor. `begin(episode)` draws this episode's fault; `after_step(...)` applies
    its physical effect and runs the detectors; `detected` names the reset state found."""

    def __init__(self, cfg: ResetConfig, rng: np.random.Generator) -> None:
        self.cfg, self.rng = cfg, rng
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

    def begin(self, episode: int, cell) -> None:
        self._restore(cell)
        self.detected, self.reason, self._applied, self._stuck_steps = None, "", False, 0
        self._last_dz, self._last_state = math.inf, None
        self.active = self.schedule.get(episode)
        if self.active is None:
            rates = self.cfg.faults
            for name in FAULTS:
                if self.rng.random() < getattr(rates, name):
                    self.active = name
                    break
        if self.active is not None:
            self.injected[self.active] = self.injected.get(self.active, 0) + 1

    def _restore(self, cell) -> None:
        cell.data.xfrc_applied[:] = 0.0
        cell.model.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_MIDPHASE)

    def before_step(self, t: int, cell) -> None:
        """Apply the fault's physical push before the step that should feel it."""
        cell.data.xfrc_applied[:] = 0.0
        if self.active == "force_spike" and not self._applied and t >= 8:
            cell.data.xfrc_applied[cell._peg_body, :3] = (250.0, 0.0, 0.0)
            self._applied = True


    def after_step(self, t: int, cell, obs: dict) -> dict:
        """Returns the observation as the actor receives it (cameras may be faulted)."""
        true = cell.true_state()
        dz = float(true[23])
        if self.active == "jam" and not self._applied and dz < -0.003:
            self._wedge(cell)
            self._applied = True
        if self.active == "calibration_drift" and not self._applied and t >= 5:
            cell._estimate = (cell._estimate[0] + 0.003, *cell._estimate[1:])
            cell._state[18] += 0.003
            self._applied = True
        if self.active == "camera_freeze" and t >= 6:
            if any(k != "state" for k in obs):
                obs = {k: (np.zeros_like(v) if k != "state" else v) for k, v in obs.items()}
            elif self._last_state is not None:
                obs = {**obs, "state": self._last_state.copy()}
        self._detect(cell, obs, dz)
        self._last_state = obs["state"].copy()
        return obs

    @staticmethod
    def _wedge(cell) -> None:
        """Close the hole onto the peg (0.3 mm interference, high friction): it sticks where it is.
        The next env.reset restores the fixture from the episode's parameters."""
        from hil.cell.model import fixture_wall_layout

        m = cell.model
        for gid, (_, pos, size, _) in zip(cell._walls, fixture_wall_layout(cell.geometry, -0.0003)):
            m.geom_pos[gid] = pos
            m.geom_size[gid] = size
            m.geom_rbound[gid] = float(np.linalg.norm(size))
            m.geom_aabb[gid] = (0.0, 0.0, 0.0, *size)
        m.geom_friction[cell._walls, 0] = 2.0
        # The walls now reach past the bounding volumes compiled into the model: without the
        # midphase MuJoCo tests every geom pair, so the new contact is found.
        m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_MIDPHASE

    def _detect(self, cell, obs: dict, dz: float) -> None:
        if self.detected:
            return
        c = self.cfg
        force = float(np.linalg.norm(obs["state"][12:15]))
        if getattr(cell, "_pstop", False):
            self.detected, self.reason = "protective_stop", f"controller: {cell._stop_reason}"
            return
        inside = dz < -0.002
        progress = self._last_dz - dz
        self._last_dz = min(self._last_dz, dz)
        self._stuck_steps = self._stuck_steps + 1 if inside and force > c.jam_force_n and progress < 0.0002 else 0
        if self._stuck_steps >= c.jam_steps:
            self.detected, self.reason = "jam", f"force {force:.0f} N with no depth progress for {c.jam_steps} steps"
            return
        frames = [v for k, v in obs.items() if k != "state"]
        if frames and any(int(f.max()) == 0 for f in frames):
            self.detected, self.reason = "camera_fault", "black frames"
        elif self._last_state is not None and np.array_equal(obs["state"], self._last_state):
            self.detected, self.reason = "camera_fault", "observation frozen"

    def probe(self, cell) -> bool:
        """The calibration probe: touch the fixture, compare with the estimate (True = pass)."""
        # In sim the probe's measurement is the epoch's calibration; a drift is the distance
        # of the estimate in use from it.
        est = np.array(cell._estimate[:2])
        epoch = np.array(cell.params.fixture_estimate[:2])
        ok = float(np.linalg.norm(est - epoch)) <= self.cfg.probe_tolerance_m
        if not ok and not self.detected:
            self.detected, self.reason = "camera_fault", "calibration probe: fixture estimate drifted"
        return ok

    def episode_end(self, cell) -> None:
        if not self.detected:
            self.probe(cell)
        if self.active == "reward_ambiguity" and not self.detected:
            self.detected, self.reason = "reward_ambiguity", "ambiguous reward label (injected)"
        self._restore(cell)
