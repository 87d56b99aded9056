"""The actor's side of resets: the reset-owner FSM, fault injection and the reset procedure
between episodes, with the learner's training freeze for reward ambiguity.

As an actor hook: `begin` hands the loop the observation of the reset it already ran
(or resets the cell for the first episode) and starts the FSM; `before` enforces who may
command the cell and applies a fault's push; `after` lets the fault act on what the
actor observes (a detected fault ends the episode); `end` runs the reset of the state
the episode ended in (which performs the next env.reset and checks its evidence) and
says whether the episode's transitions are quarantined.
"""

from __future__ import annotations

import time
from dataclasses import asdict, replace

import numpy as np

from hil.actors.hooks import ActorHook, EpisodeEnd, EpisodeStart, Events, StepDone, StepStart
from hil.cell.layout import wrist_force_n
from hil.cell.protocol import Cell
from hil.config import HilConfig
from hil.events import ResetRecord
from hil.messages import TrainingFreeze
from hil.resets.faults import FaultInjector
from hil.resets.fsm import ResetFSM
from hil.resets.procedure import initial_state_in_bin, run_reset

__all__ = ["ResetSide"]


class ResetSide(ActorHook):
    FREEZE_RESEND_S = 0.25  # while a freeze holds, it is published again this often
    # Faults act on the observation before anyone reads it; the reset follows the classifier's verdict.
    RANK = {"begin": 20, "before": 40, "after": 10, "end": 30}

    def __init__(self, actor_id: str, cfg: HilConfig, env, cell: Cell, events: Events, transport=None, keys=None,
                 seed: int = 0) -> None:
        self.id, self.cfg, self.env, self.cell, self.events = actor_id, cfg, env, cell, events
        self.transport, self.keys = transport, keys
        self.rng = np.random.default_rng(seed + 4242)
        self.fsm = ResetFSM(actor_id)
        cams = cfg.cell.cameras
        self.faults = FaultInjector(cfg.resets, self.rng, (cams.height, cams.width, 3) if cams.names else None)
        self.records: list[ResetRecord] = []
        self.charges: list = []
        self.next_obs: dict | None = None
        self.freeze_seq = 0
        self._last_freeze: TrainingFreeze | None = None

    # -- as an actor hook -----------------------------------------------------------------------
    def begin(self, start: EpisodeStart) -> EpisodeStart:
        obs, self.next_obs = self.next_obs, None  # the reset procedure already reset the cell
        if obs is None:
            obs, _ = self.env.reset(seed=start.seed)
        self.fsm.start_episode(start.episode)
        self.faults.begin(start.episode, self.cell)
        self.events.emit(self.fsm.drain_events())
        return replace(start, obs=obs)

    def before(self, step: StepStart) -> StepStart:
        self.authorize(step.authority, step.authority in ("operator", "hold"), step.authority == "estop",
                       step.t / self.cfg.cell.control_hz)
        self.faults.before_step(step.t, self.cell)
        return step

    def after(self, step: StepDone) -> StepDone:
        obs, fault = self.after_step(step.t, step.obs)
        return replace(step, obs=obs, truncated=step.truncated or (fault and not step.terminated))

    def end(self, end: EpisodeEnd) -> EpisodeEnd:
        if end.steps == 0 or end.halted:  # a halt: safe hold, no reset
            return end
        quarantined = self.end_episode(end.episode, end.steps, list(end.reward_events))
        return replace(end, quarantined=quarantined, reset_state=self.records[-1].state)

    # -- in the episode --------------------------------------------------------------------------
    def authorize(self, authority: str, operator_holds: bool, estop: bool, cell_time_s: float) -> None:
        """Enforce who may command this step (raises ResetViolation otherwise)."""
        self.fsm.cell_time_s = cell_time_s
        self.fsm.set_estop(estop)
        if not estop:
            self.fsm.set_operator(operator_holds)
            self.fsm.check("operator" if authority == "hold" else authority)  # a hold is its operator's step

    def after_step(self, t: int, obs: dict) -> tuple[dict, bool]:
        """(observation as the actor sees it, fault detected: end the episode now)."""
        obs = self.faults.after_step(t, self.cell, obs)
        return obs, self.faults.detected is not None

    # -- between episodes ------------------------------------------------------------------------
    def end_episode(self, episode: int, t: int, reward_events: list) -> bool:
        """Run the reset; returns True when the episode is quarantined (kept out of replay)."""
        self.fsm.cell_time_s = t / self.cfg.cell.control_hz
        self.fsm.set_estop(False)
        self.faults.episode_end(self.cell)
        state = self.faults.detected
        reason = self.faults.reason
        if state is None and any(e.kind == "episode_conflict" for e in reward_events):
            state, reason = "reward_ambiguity", "classifier and evaluator disagree at episode end"
        if state is None:
            self.fsm.end_episode("episode end")
            reason = "episode end"
        else:
            self.fsm.fault(state, reason)
        if self.fsm.state == "reward_ambiguity":
            self._freeze(True, reason)
        record, charges = run_reset(self.fsm, self.cfg.resets, self.cfg.cell, self.rng, reason, self._evidence)
        if record.state == "reward_ambiguity" and record.success:
            self._freeze(False, "adjudication recorded")
        self.records.append(record)
        self.charges.extend(charges)
        self.events.emit([*self.fsm.drain_events(), record, *charges], t_ns=int(self.fsm.cell_time_s * 1e9))
        return record.quarantined

    def _evidence(self) -> tuple[bool, str]:
        state = self.fsm.state
        obs, _ = self.env.reset()
        self.next_obs = obs
        if state == "reward_ambiguity":
            # The learner stays frozen meanwhile. The freeze is re-sent while it holds, so a
            # learner that (re)subscribed after the first message still honours it.
            end = time.monotonic() + self.cfg.resets.adjudication_wall_s
            while (left := end - time.monotonic()) > 0:
                time.sleep(min(self.FREEZE_RESEND_S, left))
                self._resend_freeze()
            return True, "adjudicated by the evaluator owner (evaluator verdict kept)"
        if state == "camera_fault":
            ok = self.faults.probe(self.cell) and self.rng.random() >= self.cfg.resets.probe_fail_prob
            return ok, "probe and calibration epoch " + ("pass" if ok else "fail")
        if state == "protective_stop":
            ok = not self.cell.stopped
            return ok, "controller and safety status ok" if ok else "protective stop still latched"
        if state == "jam":
            force = wrist_force_n(obs["state"])
            ok = force < self.cfg.cell.safety.force_free_n
            return ok, f"wrist force {force:.1f} N after the retreat"
        ok = initial_state_in_bin(self.cell, self.cfg.cell)
        return ok, "initial state in the card's bin" if ok else "initial state outside the card's bin"

    def _freeze(self, frozen: bool, reason: str) -> None:
        self.freeze_seq += 1
        self._last_freeze = TrainingFreeze(self.id, self.freeze_seq, frozen, reason)
        self._resend_freeze()

    def _resend_freeze(self) -> None:
        """Publish the latest freeze message again (same seq: the learner counts it once)."""
        if self.transport is not None and self._last_freeze is not None:
            self.transport.publish(self.keys.freeze, self._last_freeze.to_bytes())

    def status(self) -> dict:
        return {"resets": [asdict(r) for r in self.records], "faults_injected": dict(self.faults.injected),
                "reset_violations": self.fsm.violations}

