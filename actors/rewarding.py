"""The classifier's place in the actor's step: it reads the frames after the step, supplies
the success part of the reward, and raises reward-ambiguity events (`/hil/reward_event`).

reward = shaped terms + w_success · (classifier decision − the terms' success proxy)
reward = 1 at the classifier's first success, else 0   with reward.sparse (HIL-SERL's)

With reward.sparse the classifier's first success also ends the learner's episode, as HIL-SERL's
classifier ends its episodes: that transition is terminal, and the cell's later steps are not
sent to the learner. The cell's episode goes on to its own end, where the independent evaluator
judges it. (A reward of 1 on every step the classifier says "inserted" paid a policy more for
pressing a jammed peg 0.5 mm short of depth until the jam detector ended the episode, about 7
steps, than for inserting, about 2: it learned to jam.)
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
        self.ended_episode = -1  # the episode whose learner's part the classifier ended (sparse)
        self.ended_early = 0  # episodes it ended before the cell's own end
        self.ended_on_failure = 0  # of them, those the evaluator then judged failed

    def after(self, step: StepDone) -> StepDone:
        prob = self.model.probability(step.frames, step.obs.get("state"))
        decided = self.model.observe(step.episode, step.t, prob, step.success, step.cell_time_s)
        self._emit()
        if not self.sparse:
            reward = step.reward + self.success_weight * (float(decided) - step.record.reward_terms.success)
            return replace(step, reward=reward, classifier_prob=prob)
        if self.ended_episode == step.episode:
            return replace(step, reward=0.0, classifier_prob=prob, after_learner_end=True)
        if not decided:
            return replace(step, reward=0.0, classifier_prob=prob)
        self.ended_episode = step.episode
        ends_cell = step.terminated or step.truncated or step.quota_hit
        self.ended_early += not ends_cell
        return replace(step, reward=1.0, classifier_prob=prob, learner_terminal=True)

    def end(self, end: EpisodeEnd) -> EpisodeEnd:
        if end.steps == 0:
            return end  # a halt before the first step: nothing was scored
        if self.sparse and self.ended_episode == end.episode and not end.success:
            self.ended_on_failure += 1
        self.model.end_episode(end.episode, end.steps, end.last_prob, end.success, end.cell_time_s)
        return replace(end, reward_events=end.reward_events + tuple(self._emit()))

    def _emit(self) -> list:
        new = self.model.drain_events()
        self.kinds.update(rec.kind for rec in new)
        self.events.emit(new)
        return new

    def counters(self) -> dict:
        out = {"reward_events": dict(self.kinds), "classifier_disagreement": self.model.monitor.disagreements,
               "classifier_steps": self.model.monitor.total}
        if self.sparse:
            out.update(classifier_ended_early=self.ended_early, classifier_ended_on_failure=self.ended_on_failure)
        return out
