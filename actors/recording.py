"""The actor's MCAP recorder: one file per episode — every step's observation, proposal,
projected and sent action, reward terms and evaluator verdict; camera frames every
`actor.record_frames_every` steps; the timeline's events; the episode summary at close."""

from __future__ import annotations

from pathlib import Path

from hil.actors.hooks import ActorHook, EpisodeEnd, EpisodeStart, Events, StepDone, StepStart
from hil.records import EpisodeWriter, StepRecord, plain

__all__ = ["Recorder", "step_record"]


def step_record(actor_id: str, step: StepDone, reward_version: str) -> StepRecord:
    """The record of one step, as it goes to MCAP (and to the live view)."""
    p, rec = step.projection, step.record
    return StepRecord(
        actor=actor_id, episode=step.episode, step=step.t, cell_time_s=step.cell_time_s,
        obs=step.state.tolist(), next_obs=step.obs["state"].tolist(), policy_action=step.policy_action.tolist(),
        base_action=step.base.action.tolist(), proposal=step.proposal.tolist(), projected=p.sent.tolist(),
        sent=(p.sent if step.sent is None else step.sent).tolist(), projection_delta=p.delta.tolist(),
        projection_flags=list(p.flags.names()), phase=step.base.phase, intervened=step.authority == "operator",
        authority=step.authority, reward=step.reward, reward_terms=plain(rec.reward_terms), success=step.success,
        terminated=step.terminated, truncated=step.truncated or step.quota_hit, verdict_reason=rec.verdict.reason,
        force_n=rec.force_n, checkpoint_version=step.checkpoint_version, classifier_prob=step.classifier_prob,
        reward_version=reward_version, action_age_s=step.action_age_s, queue_delay_s=step.queue_delay_s,
        chunk_age_steps=step.base.chunk_age_steps, chunk_latency_s=step.base.chunk_latency_s,
        learner_terminal=step.learner_terminal, after_learner_end=step.after_learner_end)


class Recorder(ActorHook):
    RANK = {"begin": 30, "before": 90, "after": 40, "end": 90}  # opens after the reset; closes last

    def __init__(self, actor_id: str, out_dir: Path, events: Events, frames_every: int = 0,
                 reward_version: str = "") -> None:
        self.id, self.out_dir, self.events, self.frames_every = actor_id, Path(out_dir), events, frames_every
        self.reward_version = reward_version  # every step record carries it
        self.writer: EpisodeWriter | None = None
        self.last: StepRecord | None = None  # the step just written (the live view shows it)
        self.steps = 0

    def begin(self, start: EpisodeStart) -> EpisodeStart:
        self.writer = EpisodeWriter(self.out_dir / f"ep-{start.episode:06d}.mcap")
        self.events.writer = self.writer
        self.events.flush_pending()
        return start

    def before(self, step: StepStart) -> StepStart:
        if self.frames_every and step.t == 0:  # the reset's frames: what the first step acts on, at time 0
            for cam, image in step.frames.items():
                self.writer.write_frame(cam, image, 0)
        return step

    def after(self, step: StepDone) -> StepDone:
        self.last = step_record(self.id, step, self.reward_version)
        self.writer.write_step(self.last)
        self.steps += 1
        if self.frames_every and step.t % self.frames_every == 0:
            for cam, image in step.frames.items():
                self.writer.write_frame(cam, image, int(step.cell_time_s * 1e9))
        return step

    def end(self, end: EpisodeEnd) -> EpisodeEnd:
        self.writer.close(end.record(), t_ns=int(end.cell_time_s * 1e9))
        self.writer = self.events.writer = None
        return end

    def counters(self) -> dict:
        return {"mcap_steps": self.steps}

