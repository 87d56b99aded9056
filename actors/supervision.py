"""The actor's side of supervision: what the operator sees, and who commands each step.

Before every step the actor publishes what a person at the cell sees (`state/<actor>`),
takes the operator's messages at the step boundary (`AuthorityGate`) and says who acts.
In lockstep (simulation) it waits for the operator's reply to every state; in realtime
it waits for the control tick, and a takeover or E-stop preempts the wait. Between
episodes a latched E-stop holds the cell until the safety operator clears it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from hil.actors.authority import AuthorityGate
from hil.actors.hooks import ActorHook, EpisodeEnd, EpisodeStart, Events, StepDone, StepStart
from hil.cell.layout import STATE_DIM, wrist_force_n
from hil.cell.protocol import Cell
from hil.config import OperatorConfig
from hil.keys import Keys
from hil.messages import ActorState
from hil.residual import alpha_at

__all__ = ["OperatorLink"]


VIEW_CAMERAS = ("front", "wrist")  # what the supervisor's window shows


class OperatorLink(ActorHook):
    """While an operator asks for a view (`OperatorMessage.view`), each state carries the
    supervisor's cameras at that size, rendered here even when the policy uses none, with the
    calibration estimate's place in them and the last step's proposal and sent action;
    `view_s` is the rendering's cost (s, summed), paid only then."""

    RANK = {"begin": 10, "before": 30, "after": 60, "end": 20}  # the E-stop wait comes before the reset

    def __init__(self, actor_id: str, gate: AuthorityGate, cfg: OperatorConfig, transport, keys: Keys,
                 events: Events, cell: Cell | None, period_s: float, halted: Callable[[], bool] = lambda: False,
                 clock: Callable[[], float] = time.monotonic, service: Callable[[], None] = lambda: None,
                 residual_alpha: tuple[float, ...] = (), viewable=None, force_limit_n: float = 0.0) -> None:
        self.id, self.gate, self.cfg, self.transport, self.keys = actor_id, gate, cfg, transport, keys
        self.events, self.cell, self.period_s, self.halted, self.clock = events, cell, period_s, halted, clock
        self.service = service  # keeps acks and heartbeats flowing while the E-stop holds
        self.residual_alpha = residual_alpha  # the actor's α by phase in residual mode, () otherwise
        self.viewable, self.force_limit_n = viewable, force_limit_n  # hil.cell.protocol.ViewableCell | None
        self.last_proposal: tuple[float, ...] = ()
        self.last_sent: tuple[float, ...] = ()
        self.view_frames = self.view_s = 0  # rendered view states, and their rendering time (s)
        self.marks_s = self.publish_s = 0.0  # projecting the marks; encoding and publishing states (s)
        self.view: dict[str, np.ndarray] = {}  # the last view rendered (the live view reuses it)
        self.view_step: tuple[int, int] = (-1, -1)  # (episode, step) it shows
        self.view_marks: dict = {}
        self._last_shown: tuple | None = None  # (episode, step, state, phase) of the last state shown in an episode
        self._last_base: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)  # the last base action shown (its length: the action's)

    # -- as an actor hook -----------------------------------------------------------------------
    def begin(self, start: EpisodeStart) -> EpisodeStart:
        if self.gate.estop and not self._wait_estop_clear(start.episode):
            return replace(start, halted=True)
        return start

    def before(self, step: StepStart) -> StepStart:
        t0 = self.clock()
        authority, action = self._listen(step)
        # Waiting for the operator's reply or the tick holds the simulated cell still.
        return replace(step, authority=authority, operator_action=action, paused_s=step.paused_s + self.clock() - t0,
                       command_stamp=self._on_my_clock(self.gate.action_stamp) if authority == "operator" else 0.0)

    def _on_my_clock(self, stamp: float) -> float:
        """An operator's stamp (the gate's wall clock, shared across processes) on this hook's clock."""
        return self.clock() - (self.gate.clock() - stamp)

    def after(self, step: StepDone) -> StepDone:
        sent = step.projection.sent if step.sent is None else step.sent
        self.last_proposal = tuple(float(v) for v in step.proposal)
        self.last_sent = tuple(float(v) for v in sent)
        return step

    def end(self, end: EpisodeEnd) -> EpisodeEnd:
        self.last_proposal = self.last_sent = ()
        self.gate.at(end.episode, end.steps, end.cell_time_s)
        self.gate.end_episode()
        self.events.emit(self.gate.drain_records())
        if self.gate.estop and not end.halted and not self._wait_estop_clear(end.episode + 1):
            return replace(end, halted=True)  # never cleared: the cell stays held, no reset runs
        return end

    # -- the operator side ----------------------------------------------------------------------
    def _listen(self, step: StepStart) -> tuple[str, np.ndarray | None]:
        """Show the operator this state, take its messages at the step boundary, say who acts."""
        gate, t = self.gate, step.t
        gate.at(step.episode, t, t * self.period_s)
        alpha = (alpha_at(self.residual_alpha, step.base.phase_index) if self.residual_alpha else -1.0)
        show = lambda: self._publish_state(step.episode, t, step.state, step.base.phase, step.frames,  # noqa: E731
                                           step.base.action, alpha)
        show()
        if self.cfg.in_lockstep:
            gate.wait_reply(t, self.cfg.reply_timeout_s, show)
        else:
            # Realtime: wait for the tick, but a takeover or E-stop preempts the wait, so the
            # operator's first command goes out without waiting out the policy's period.
            while self.clock() < step.next_tick:
                if gate.poll(block_s=max(0.0, min(0.01, step.next_tick - self.clock()))):
                    if gate.holder == "operator":
                        gate.poll(block_s=0.01)  # the operator's first command follows its takeover
                    break
        gate.poll()
        authority, action = gate.command()
        self.events.emit(gate.drain_records())
        return authority, action

    def _publish_state(self, episode: int, t: int, state: np.ndarray, phase: str,
                       frames: dict[str, np.ndarray], base_action=None, alpha: float = -1.0) -> None:
        gate = self.gate
        true_state = self.cell.true_state() if self.cell is not None else state
        if base_action is None:  # between episodes: the action interface the last step had
            base_action = self._last_base
        self._last_base = tuple(float(v) for v in base_action)
        frames = {k: v for k, v in frames.items() if k in VIEW_CAMERAS}  # the window's cameras; a stock env's stay in MCAP
        authority = "estop" if gate.estop else gate.holder
        # Between episodes (t < 0) only an E-stop shows the cell: it holds still, as last seen.
        px = gate.wants_view() if self.viewable is not None and (t >= 0 or gate.estop) else 0
        if t >= 0:
            self._last_shown = (episode, t, state, phase)
        marks: dict = {}
        if px:
            if self.view_step != (episode, t) or next(iter(self.view.values())).shape[0] != px:
                t0 = time.perf_counter()
                self.view = self.viewable.render_views(VIEW_CAMERAS, px)
                t1 = time.perf_counter()
                self.view_marks = self.viewable.view_marks(VIEW_CAMERAS, px)
                self.view_s += t1 - t0
                self.marks_s += time.perf_counter() - t1
                self.view_frames += 1
                self.view_step = (episode, t)
            frames, marks = {**frames, **self.view}, self.view_marks
        t0 = time.perf_counter()
        force = wrist_force_n(state) if self.cell is not None else 0.0  # a stock env has no wrist
        msg = ActorState(self.id, episode, t, phase, authority, gate.estop, force, time.time(),
                         state, true_state, frames, tuple(float(v) for v in base_action), float(alpha),
                         self.last_proposal, self.last_sent, self.force_limit_n, marks, gate.notices())
        self.transport.publish(self.keys.state(self.id), msg.to_bytes())
        self.publish_s += time.perf_counter() - t0

    def _wait_estop_clear(self, episode: int) -> bool:
        """Between episodes under a latched E-stop: keep showing the state until the safety
        operator clears it (True) or the wait runs out (False: the actor halts)."""
        deadline = self.clock() + self.cfg.estop_wait_s
        # Step -1 of the coming episode (between episodes), showing the cell as it was left, still:
        # its last state and its cameras (a person must see it to clear the stop).
        state = self._last_shown[2] if self._last_shown else np.zeros(STATE_DIM if self.cell else 0, np.float32)
        while self.gate.estop and self.clock() < deadline and not self.halted():
            self.gate.at(episode, 0, 0.0)
            self._publish_state(episode, -1, state, "estop", {})
            self.gate.poll(block_s=0.05)
            self.service()
        self.events.emit(self.gate.drain_records(), defer=True)  # into the next episode's file: the clear, its charge
        return not self.gate.estop

    def counters(self) -> dict:
        return {"operator": dict(self.gate.counts), "operator_rejected": dict(self.gate.rejections.counts),
                "supervisor_view": {"frames": self.view_frames, "render_s": self.view_s, "marks_s": self.marks_s,
                                    "state_publish_s": self.publish_s}}
