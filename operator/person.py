"""A supervisor that models a person at the cell (`operator.supervisor.preset = "person"`).

What a person has that the first wave's oracle did not:
- a reaction delay (lognormal, in control steps) between noticing and the first command;
- limited attention: a non-safety event is noticed with probability `attention`, once per
  onset; a force spike (a safety trigger) is always noticed;
- limited precision: the hole is seen to about `perception_sd_m` (one bias per takeover),
  not the simulator's truth to the micron;
- fatigue: over the minutes since the last rest, reaction slows and attention falls by
  `fatigue_per_hour`; every `rest_every_min` of shift the person rests `rest_min`
  (`rest_minutes` in its status, charged by the report as supervision time).

How it corrects, after HIL-SERL's practice:
- patience: no correction but a safety one before the policy has had `patience_steps`
  in the phases where it can act (α > 0);
- a short corrective motion from the current state toward the perceived hole, through the
  policy's action interface: in residual mode base + α·δa with δa ∈ [−1, 1] (so the replay
  label is exact); no skill restart;
- a part seen turned against the hole (`askew_rad`, perceived to `perception_sd_rad`) is left
  alone until it presses on the fixture (`contact_force_n`); then the person turns it toward
  the hole while the skill keeps pressing, and hands back once it is seated;
- handback as soon as the peg is engaged in the chamfer (`engage_depth_m`) and square to the
  hole, after a force spike once the force has eased (below half the spike threshold), or
  after `correction_steps`;
- trust: corrections taper as the policy's recent success (over `trust_window` episodes,
  judged by what the person sees at the episode's end) rises towards `trust_success`;
- with `recheck_before_acting`, when the first command is due the person looks again and
  lets be an event that has passed (counted as "<trigger>:passed" in `missed`).
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable

import numpy as np

from hil.cell.layout import FIXTURE_ESTIMATE, TCP_IN_FIXTURE
from hil.config import ActionConfig, SupervisorConfig
from hil.messages import ActorState, OperatorMessage, first_seq, supervisor_message

__all__ = ["PersonSupervisor", "SEEN_INSERTED_M"]

SEEN_INSERTED_M = 0.004  # the peg this deep at the episode's end looks inserted to the person
_MIN_BACKOFF_STEPS = 2  # after a force spike the person backs off at least this long


class PersonSupervisor:
    """`on_state(state) -> messages` for one actor; exactly one reply per state (lockstep)."""

    def __init__(self, sender: str, cfg: SupervisorConfig, action: ActionConfig | None = None,
                 period_s: float = 0.1, seed: int = 0, clock: Callable[[], float] = time.time) -> None:
        self.sender, self.cfg, self.action, self.period_s, self.clock = sender, cfg, action or ActionConfig(), period_s, clock
        self.rng = np.random.default_rng(seed)
        self.seq = first_seq()  # a restarted operator numbers on after its predecessor
        self.episode = -1
        self.recent: deque[bool] = deque(maxlen=cfg.trust_window)
        self.triggers: dict[str, int] = {}
        self.missed: dict[str, int] = {}  # events not noticed, or noticed and let be (trust)
        self.shift_steps = 0  # steps watched since the last rest
        self.rests = 0
        self._last_dz = 0.0
        self._new_episode(-1, 0)

    # -- the person's state ------------------------------------------------------------------
    def _new_episode(self, episode: int, step: int) -> None:
        if self.episode >= 0:
            self.recent.append(self._last_dz < -SEEN_INSERTED_M)  # what the person saw at the end
        self.episode, self.holding, self.takeovers_this_episode = episode, False, 0
        self.active_steps = 0  # steps so far where the policy could act (α > 0)
        self.pending: tuple[str, int] | None = None  # (trigger, step the first command is due)
        self.onsets: dict[str, bool] = {}  # trigger → condition held at the previous step
        self._best_dz, self._best_at = math.inf, step
        self.bias = np.zeros(3)  # perception error of this takeover: x, y (m), yaw (rad)
        self._dyaw = 0.0

    @property
    def fatigue(self) -> float:
        """1 at the start of a shift, growing linearly with the hours since the last rest."""
        return 1.0 + self.cfg.fatigue_per_hour * self.shift_steps * self.period_s / 3600.0

    def willingness(self) -> float:
        """How readily the person corrects a non-safety event: falls as recent success rises."""
        rate = sum(self.recent) / len(self.recent) if self.recent else 0.0
        return float(np.clip(1.0 - rate / self.cfg.trust_success, self.cfg.min_willingness, 1.0))

    def reaction_steps(self) -> int:
        c = self.cfg
        mean = max(c.reaction_steps_mean, 1e-6) * self.fatigue
        sd = c.reaction_steps_sd * self.fatigue
        sigma2 = math.log(1.0 + (sd / mean) ** 2)  # lognormal with this mean and sd
        return max(1, int(round(self.rng.lognormal(math.log(mean) - sigma2 / 2, math.sqrt(sigma2)))))

    @property
    def rest_minutes(self) -> float:
        return self.rests * self.cfg.rest_min

    # -- one state -----------------------------------------------------------------------------
    def _msg(self, kind: str, reply_to: int, action=None) -> OperatorMessage:
        self.seq += 1
        return supervisor_message(self.sender, self.seq, self.clock(), kind, reply_to, action)

    def on_state(self, st: ActorState) -> list[OperatorMessage]:
        c = self.cfg
        if st.episode != self.episode:
            self._new_episode(st.episode, st.step)
        if st.step < 0 or st.estop:
            self.holding, self.pending = False, None
            return [self._msg("watch", st.step)]
        self.shift_steps += 1
        if self.shift_steps * self.period_s >= c.rest_every_min * 60.0:
            self.shift_steps, self.rests = 0, self.rests + 1  # a rest: fatigue starts over
        dx, dy, dz, dyaw = (float(v) for v in st.true_state[TCP_IN_FIXTURE])
        self._dyaw = dyaw  # the part's yaw against the hole, as a person sees it (before perception noise)
        self._last_dz = dz
        self.active_steps += st.alpha != 0.0
        if dz < self._best_dz - c.stall_progress_m:
            self._best_dz, self._best_at = dz, st.step
        if self.holding:
            if st.authority != "operator" and st.step > self.start_step + 1:
                self.holding = False  # the actor ended the takeover (episode end, E-stop)
            else:
                return self._correct(st, dx, dy, dz)
        self._notice(st, dz, math.hypot(dx, dy))
        if self.pending is not None and st.step >= self.pending[1]:
            trigger, _ = self.pending
            self.pending = None
            if c.recheck_before_acting and not self._still(trigger, st, dz, math.hypot(dx, dy)):
                self.missed[f"{trigger}:passed"] = self.missed.get(f"{trigger}:passed", 0) + 1
                return [self._msg("watch", st.step)]
            self.triggers[trigger] = self.triggers.get(trigger, 0) + 1
            self.holding, self.start_step, self.trigger = True, st.step, trigger
            self.takeovers_this_episode += 1
            self.bias = np.concatenate([self.rng.normal(0.0, c.perception_sd_m, 2),
                                        self.rng.normal(0.0, c.perception_sd_rad, 1)])
            return [self._msg("takeover", st.step), *self._correct(st, dx, dy, dz)]
        return [self._msg("watch", st.step)]

    def _eased(self, st: ActorState) -> bool:
        """A spike is over once the force is below half the spike threshold."""
        return st.force_n < 0.5 * self.cfg.force_spike_n

    def _still(self, trigger: str, st: ActorState, dz: float, lateral: float) -> bool:
        """Does the event the person noticed still call for a hand on the controls?"""
        c = self.cfg
        if trigger == "force_spike":
            return not self._eased(st)
        if trigger == "misaligned":
            return lateral > c.misalign_m and dz > -c.engage_depth_m
        if trigger == "askew":
            return abs(self._dyaw) > c.askew_rad / 2 and dz > -c.engage_depth_m
        return st.step - self._best_at >= c.person_stall_steps  # a stall: still no depth progress

    def _notice(self, st: ActorState, dz: float, lateral: float) -> None:
        """Events as a person perceives them: onsets, attention, patience and trust."""
        c = self.cfg
        if self.pending is not None or self.takeovers_this_episode >= c.max_takeovers_per_episode:
            return
        near = dz < c.near_contact_m
        conditions = {"force_spike": st.force_n > c.force_spike_n,
                      "misaligned": near and lateral > c.misalign_m and dz > -0.001,
                      "askew": near and abs(self._dyaw) > c.askew_rad and st.force_n > c.contact_force_n
                      and dz > -c.engage_depth_m,
                      "stall": near and dz > -c.engage_depth_m and st.step - self._best_at >= c.person_stall_steps}
        patient = self.active_steps < c.patience_steps
        for trigger, now in conditions.items():
            safety = trigger == "force_spike"
            if patient and not safety:
                continue  # not looked at yet: an event that lasts past the window is an onset then
            onset = now and not self.onsets.get(trigger, False)
            self.onsets[trigger] = now
            if not onset:
                continue
            attention = 1.0 if safety else max(0.0, c.attention * (2.0 - self.fatigue))
            if not safety and (self.rng.random() >= attention or self.rng.random() >= self.willingness()):
                self.missed[trigger] = self.missed.get(trigger, 0) + 1
                continue
            self.pending = (trigger, st.step + self.reaction_steps())
            return

    def _correct(self, st: ActorState, dx: float, dy: float, dz: float) -> list[OperatorMessage]:
        """One short corrective command toward the perceived hole, or the handback."""
        c = self.cfg
        held = st.step - self.start_step
        if self.trigger == "force_spike":  # back off until the force has eased, then hand back
            done = held >= _MIN_BACKOFF_STEPS and self._eased(st)
        else:  # engaged in the chamfer (a part seen askew: and square to the hole)
            done = dz < -c.engage_depth_m and math.hypot(dx, dy) < c.misalign_m and (
                self.trigger != "askew" or abs(self._dyaw + self.bias[2]) < c.askew_rad / 2)
        # Turning a part in takes longer than a nudge, and handing back early lets the skill turn
        # the gripper square again (the part with it): a turn lasts up to max_takeover_steps.
        limit = c.max_takeover_steps if self.trigger == "askew" else c.correction_steps
        if done or held >= limit:
            self.holding = False
            self._best_dz, self._best_at = dz, st.step
            return [self._msg("handback", st.step)]
        return [self._msg("action", st.step, self.command(st, dx, dy))]

    def command(self, st: ActorState, dx: float, dy: float) -> np.ndarray:
        """The person's command (4,): lateral toward the hole as perceived, the base's z (a spike
        backs off), the part turned toward the hole where it is seen askew (else the base's
        yaw), expressed through the policy's action interface."""
        c, a = self.cfg, self.action
        ex, ey = dx + self.bias[0], dy + self.bias[1]
        yaw = float(st.state[FIXTURE_ESTIMATE][2])
        cy, sy = math.cos(yaw), math.sin(yaw)
        base = np.asarray(st.base_action, np.float64)
        want = base.copy()
        want[0] = -c.correction_gain * (cy * ex - sy * ey) / a.scale_pos_m
        want[1] = -c.correction_gain * (sy * ex + cy * ey) / a.scale_pos_m
        seen_yaw = self._dyaw + self.bias[2]
        if self.trigger == "askew" or abs(seen_yaw) > c.askew_rad:  # turn the part, keep pressing
            want[3] = -c.correction_gain * seen_yaw / a.scale_yaw_rad
        if st.force_n > c.force_spike_n:
            want[2] = 0.5  # back off: up
        if st.alpha < 0.0:  # not a residual actor: any action in [−1, 1]
            return np.clip(want, -1.0, 1.0)
        if self.trigger == "force_spike" or st.alpha == 0.0:
            return np.clip(want, -1.0, 1.0)  # safety first: such a label may be clipped (counted)
        delta = np.clip((want - base) / st.alpha, -1.0, 1.0)
        return base + st.alpha * delta

    def status(self) -> dict:
        return {"triggers": self.triggers, "missed": self.missed, "rests": self.rests,
                "rest_minutes": self.rest_minutes, "willingness": self.willingness(), "fatigue": self.fatigue}
