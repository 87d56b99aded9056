"""Two hooks for the cheaper arms, each changing the cell outside the policy:

    CalibrationProbe  before each episode, the calibration owner's touch probe
                      (`hil.budgets.arms.probe`) on the same seed, then the episode with the
                      measured calibration error subtracted from its estimate; with
                      `part_probe`, also the probe of the part's turn in the gripper
                      (`hil.budgets.arms.part_probe`), whose turn the estimate's yaw then carries
    GainSchedule      the tuned controller gains, only in the phases the card allows,
                      ramped at most `max_rate` per control step; the cell's instability
                      fallback (`AdaptableCell.set_gains`) overrides it for the episode

Both emit `ControlEvent`s on the actor's timeline (MCAP `/hil/control_event`).
"""

from __future__ import annotations

from dataclasses import replace

from hil.actors.hooks import ActorHook, EpisodeStart, Events, StepDone, StepStart
from hil.budgets.arms.plan import TunableParam
from hil.cell.protocol import AdaptableCell
from hil.events import ControlEvent
from hil.budgets.arms.part_probe import PartProbeResult, part_yaw_probe
from hil.budgets.arms.probe import ProbeResult, touch_probe
from hil.residual import PHASES
from hil.safety import SafetyLayer

__all__ = ["CalibrationProbe", "GainSchedule"]


class CalibrationProbe(ActorHook):
    RANK = {"begin": 35}  # after the recorder opened the episode's file: the probe's event goes in it

    def __init__(self, actor_id: str, env, cell: AdaptableCell, safety: SafetyLayer, events: Events,
                 max_force_n: float, max_speed_m_s: float, part_probe: bool = False) -> None:
        self.id, self.env, self.cell, self.safety, self.events = actor_id, env, cell, safety, events
        self.max_force_n, self.max_speed_m_s, self.part_probe = max_force_n, max_speed_m_s, part_probe
        self.results: list[ProbeResult] = []
        self.part_results: list[PartProbeResult] = []

    def begin(self, start: EpisodeStart) -> EpisodeStart:
        self.cell.recalibrate((0.0, 0.0, 0.0))  # probe against the camera's own estimate
        obs = self.env.reset(seed=start.seed)[0]
        result = touch_probe(self.env, self.cell, self.safety, obs, self.max_force_n, self.max_speed_m_s)
        self.results.append(result)
        correction = result.correction if result.ok else (0.0, 0.0, 0.0)
        self.cell.recalibrate(correction)
        obs = self.env.reset(seed=start.seed)[0]  # the same episode, from its start, with the new estimate
        detail = (f"error {result.error_before_mm:.2f} → {result.error_after_mm:.2f} mm, "
                  f"{result.contacts} contacts, {result.cell_s:.1f} s" if result.ok else f"failed: {result.reason}")
        events = [ControlEvent(self.id, start.episode, 0, "calibration_probe", detail, 0.0)]
        if self.part_probe:  # the same part, from the cycle's start: the probe's time is the cycle's ΔT
            part = part_yaw_probe(self.env, self.cell, self.safety, obs, self.max_force_n, self.max_speed_m_s)
            self.part_results.append(part)
            self.cell.recalibrate(tuple(a + b for a, b in zip(correction, part.correction)))
            obs = self.env.reset(seed=start.seed)[0]
            events.append(ControlEvent(self.id, start.episode, 0, "part_probe",
                                       (f"turn {part.measured_yaw_rad:+.3f} rad (error {part.yaw_error_after_rad:.3f}), "
                                        f"{part.contacts} contacts, {part.cell_s:.1f} s") if part.ok
                                       else f"failed: {part.reason}", 0.0))
        self.events.emit(events)
        return replace(start, obs=obs)


class GainSchedule(ActorHook):
    RANK = {"before": 35, "after": 15}  # after authority is settled, before the step runs

    def __init__(self, actor_id: str, cell: AdaptableCell, events: Events, tuned: dict[str, float],
                 params: tuple[TunableParam, ...]) -> None:
        self.id, self.cell, self.events = actor_id, cell, events
        self.params = {p.name.split(".", 1)[1]: p for p in params if p.name.startswith("controller.")}
        self.tuned = {k.split(".", 1)[1]: v for k, v in tuned.items() if k.startswith("controller.")}
        self.fallbacks = 0

    def before(self, step: StepStart) -> StepStart:
        if not self.tuned or self.cell.gain_fallback:
            return step
        phase = PHASES[step.base.phase_index] if 0 <= step.base.phase_index < len(PHASES) else ""
        approved, now = self.cell.approved_gains, self.cell.gains
        changes = {}
        for name, value in self.tuned.items():
            p = self.params[name]
            target = value if phase in p.phases else getattr(approved, name)
            current = getattr(now, name)
            delta = target - current
            if p.max_rate > 0 and abs(delta) > p.max_rate:
                delta = p.max_rate if delta > 0 else -p.max_rate
            if delta:
                changes[name] = current + delta
        if changes:
            self.cell.set_gains(replace(now, **changes))  # refused once the fallback holds the approved gains
        return step

    def after(self, step: StepDone) -> StepDone:
        why = getattr(step.record, "gain_fallback", "")
        if why:
            self.fallbacks += 1
            self.events.emit([ControlEvent(self.id, step.episode, step.t, "gain_fallback", why, step.cell_time_s)])
        return step
