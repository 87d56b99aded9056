"""The actor's part of the live rerun view (`hil block run --viz live`): each step as the MCAP
record has it, the TCP path at each episode's end, and camera frames (`hil.viewlog`).

Frames: the cell's own cameras when the policy uses them; otherwise the view cameras rendered
every `viz.camera_every` steps at `viz.camera_px` (or the supervisor's view when an operator
is looking), which also go into the episode's MCAP file, so that `--viz` afterwards shows what
the live view showed.
"""

from __future__ import annotations

import time

from hil.actors.hooks import ActorHook, EpisodeEnd, EpisodeStart, Events, StepDone
from hil.actors.recording import Recorder
from hil.actors.supervision import VIEW_CAMERAS, OperatorLink
from hil.config import VizConfig
from hil.viewlog import ViewLog

__all__ = ["LiveView"]


class LiveView(ActorHook):
    RANK = {"begin": 35, "after": 45, "end": 85}  # after the recorder opened / wrote, before it closes

    def __init__(self, actor_id: str, view: ViewLog, cfg: VizConfig, recorder: Recorder, events: Events,
                 viewable=None, operator: OperatorLink | None = None, first_tick: int = 0) -> None:
        self.id, self.view, self.cfg, self.recorder, self.events = actor_id, view, cfg, recorder, events
        self.viewable, self.operator = viewable, operator
        self.tick = first_tick  # the actor's steps over every episode: the `step` timeline
        self.path: list = []
        self.log_s = self.render_s = 0.0  # time in rerun calls / in rendering for it (s)
        self.rendered = 0

    def begin(self, start: EpisodeStart) -> EpisodeStart:
        self.path = []
        return start

    def _frames(self, step: StepDone) -> dict:
        if step.frames:
            return step.frames  # the cell's own cameras (the recorder writes them)
        op = self.operator
        due = self.cfg.camera_every and self.viewable is not None and step.t % self.cfg.camera_every == 0
        if not due:
            return {}
        if op is not None and op.view and op.view_step == (step.episode, step.t - 1):
            frames = op.view  # the supervisor's window rendered this state already: shown, not rendered again
        else:
            t0 = time.perf_counter()
            frames = self.viewable.render_views(VIEW_CAMERAS, self.cfg.camera_px)
            self.render_s += time.perf_counter() - t0
            self.rendered += 1
        writer = self.events.writer
        if writer is not None:
            for cam, image in frames.items():
                writer.write_frame(cam, image, int(step.cell_time_s * 1e9))
        return frames

    def after(self, step: StepDone) -> StepDone:
        if not self.view.enabled:
            return step
        record = self.recorder.last
        frames = self._frames(step)
        t0 = time.perf_counter()
        self.tick += 1
        d = vars(record)  # the record's fields (reward_terms is a dict already), no deep copy
        self.view.frames(self.id, self.tick, frames)
        self.view.step(self.id, self.tick, d)
        self.path.append(d["next_obs"][:3])
        self.log_s += time.perf_counter() - t0
        return step

    def end(self, end: EpisodeEnd) -> EpisodeEnd:
        if self.view.enabled:
            self.view.episode(self.id, self.tick, end.episode, self.path, bool(end.success))
        return end

    def counters(self) -> dict:
        return {"live_view": {"log_s": self.log_s, "render_s": self.render_s, "rendered": self.rendered,
                              "on": self.view.enabled}}
