"""The scripted supervisor: stands in for a person watching the cell in simulation.

It sees what a person sees (`ActorState.true_state`: the fixture at its true pose)
and takes over when the wrist force spikes, when the peg is grossly misaligned near
contact, or when insertion stalls (no depth progress near contact). It corrects with
the nominal skill driven from the true fixture pose, and hands back once the peg is
in the hole (or after `max_takeover_steps`). Thresholds: `SupervisorConfig`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

from hil.cell.layout import TCP_IN_FIXTURE
from hil.cell.skill import NominalSkill
from hil.config import ActionConfig, SkillConfig, SupervisorConfig
from hil.messages import ActorState, OperatorMessage, first_seq, supervisor_message

__all__ = ["ScriptedSupervisor"]



class ScriptedSupervisor:
    """`on_state(state) -> messages` for one actor; exactly one reply per state (lockstep)."""

    def __init__(self, sender: str, cfg: SupervisorConfig, action: ActionConfig | None = None,
                 clock: Callable[[], float] = time.time, skill: SkillConfig | None = None) -> None:
        self.sender, self.cfg, self.clock = sender, cfg, clock
        self.skill = NominalSkill(action or ActionConfig(), skill)
        self.seq = first_seq()  # a restarted operator numbers on after its predecessor
        self.episode = -1
        self.holding = False
        self.takeovers_this_episode = 0
        self.triggers: dict[str, int] = {}
        self._start_step = 0
        self._best_dz = math.inf
        self._best_at = 0

    def _msg(self, kind: str, reply_to: int, action=None) -> OperatorMessage:
        self.seq += 1
        return supervisor_message(self.sender, self.seq, self.clock(), kind, reply_to, action)

    def on_state(self, st: ActorState) -> list[OperatorMessage]:
        c = self.cfg
        if st.episode != self.episode:
            self.episode, self.holding, self.takeovers_this_episode = st.episode, False, 0
            self._best_dz, self._best_at = math.inf, st.step
        if st.step < 0 or st.estop:
            self.holding = False
            return [self._msg("watch", st.step)]
        if self.holding and st.authority != "operator" and st.step > self._start_step:
            self.holding = False  # the actor ended the takeover (episode end, E-stop)
        dx, dy, dz, _ = (float(v) for v in st.true_state[TCP_IN_FIXTURE])
        lateral = math.hypot(dx, dy)
        if dz < self._best_dz - c.stall_progress_m:
            self._best_dz, self._best_at = dz, st.step
        if not self.holding:
            trigger = self._trigger(st, dz, lateral)
            if trigger is None or self.takeovers_this_episode >= c.max_takeovers_per_episode:
                return [self._msg("watch", st.step)]
            self.triggers[trigger] = self.triggers.get(trigger, 0) + 1
            self.holding, self._start_step = True, st.step
            self.takeovers_this_episode += 1
            self.skill.reset()
            return [self._msg("takeover", st.step), self._msg("action", st.step, self.skill.act(st.true_state))]
        recovered = dz < -c.handback_depth_m
        if recovered or st.step - self._start_step >= c.max_takeover_steps:
            self.holding = False
            self._best_dz, self._best_at = dz, st.step
            return [self._msg("handback", st.step)]
        return [self._msg("action", st.step, self.skill.act(st.true_state))]

    def _trigger(self, st: ActorState, dz: float, lateral: float) -> str | None:
        c = self.cfg
        if st.force_n > c.force_spike_n:
            return "force_spike"
        near = dz < c.near_contact_m
        if near and lateral > c.misalign_m and dz > -0.001:
            return "misaligned"
        if near and dz > -c.handback_depth_m and st.step - self._best_at >= c.stall_steps:
            return "stall"
        return None
