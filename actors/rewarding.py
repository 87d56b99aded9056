"""The classifier's place in the actor's step: it reads the frames after the step, supplies
the success part of the reward, and raises reward-ambiguity events (`/hil/reward_event`).

reward = shaped terms + w_success · (classifier decision − the terms' success proxy)
reward = classifier decision (1 or 0)                  with reward.sparse (HIL-SERL's)
"""

from __future__ import annotations

from collections import Counter
from dataclasses import replace

from hil.actors.hooks import ActorHook, EpisodeEnd, Events, StepDone

__all__ = ["ClassifierHook"]


class ClassifierHook(ActorHook):
    RANK = {"after": 20, "end": 10}  # after faults changed the frames; its verdict before the reset side's

    def __init__(self, model, success_weight: float, events: Events, sparse: bool = False) -> None:
        self.model, self.success_weight, self.events = model, success_weight, events  # rewards.runtime.ClassifierReward
        self.sparse = sparse
        self.kinds: Counter[str] = Counter()

    def after(self, step: StepDone) -> StepDone:
        prob = self.model.probability(step.frames, step.obs.get("state"))
        decided = self.model.observe(step.episode, step.t, prob, step.success, step.cell_time_s)
        if self.sparse:
            reward = float(decided)
        else:
            reward = step.reward + self.success_weight * (float(decided) - step.record.reward_terms.success)
        self._emit()
        return replace(step, reward=reward, classifier_prob=prob)

    def end(self, end: EpisodeEnd) -> EpisodeEnd:
        if end.steps == 0:
            return end  # a halt before the first step: nothing was scored
        self.model.end_episode(end.episode, end.steps, end.last_prob, end.success, end.cell_time_s)
        return replace(end, reward_events=end.reward_events + tuple(self._emit()))

    def _emit(self) -> list:
        new = self.model.drain_events()
        self.kinds.update(rec.kind for rec in new)
        self.events.emit(new)
        return new

    def counters(self) -> dict:
        return {"reward_events": dict(self.kinds), "classifier_disagreement": self.model.monitor.disagreements,
                "classifier_steps": self.model.monitor.total}
