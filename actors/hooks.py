"""The one interface the actor's optional collaborators share, and the records they amend.

The loop (`hil.actors.loop`) runs one control step top to bottom; everything optional
— the operator link, the reset side, the keeper's meter, the reward classifier, the
outbox to the learner, the MCAP recorder — is an `ActorHook`. A hook gets a frozen
record, may return an amended copy (`dataclasses.replace`), and is called in the
order the actor was built with:

    begin(EpisodeStart) → EpisodeStart   before the episode (may supply the first observation)
    before(StepStart)   → StepStart      at the step boundary (may take authority or stop)
    after(StepDone)     → StepDone       after physics (may change obs, reward, truncation)
    end(EpisodeEnd)     → EpisodeEnd     after the last step (may quarantine or halt)

Each hook says where it stands in each call (`RANK`, lower first, default 50), because
the order differs by call: the meter's turn comes first before a step, but its charge
comes after the step is recorded; the reset side changes the observation before the
classifier reads it, but ends its episode after the classifier's verdict.

`Events` is where hooks put the typed events of the actor's timeline: each goes to the
actor's log, the open episode's MCAP file and `events/<actor>`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from hil.events import encode_event
from hil.records import EpisodeRecord

__all__ = ["ActorHook", "Hooks", "Events", "EpisodeStart", "StepStart", "StepDone", "EpisodeEnd"]


@dataclass(frozen=True)
class EpisodeStart:
    episode: int
    seed: int | None
    obs: dict | None = None  # set by a hook that already reset the cell
    halted: bool = False


@dataclass(frozen=True)
class StepStart:
    episode: int
    t: int  # steps taken so far in the episode
    state: np.ndarray  # (S,) the policy-visible state
    base: object  # hil.actors.compose.BaseAction
    next_tick: float  # the control tick this step is due (realtime operators)
    frames: dict = field(default_factory=dict)  # camera → (H, W, 3) uint8 of the current observation
    authority: str = "policy"  # "policy" | "operator" | "estop"
    operator_action: np.ndarray | None = None  # (4,) while the operator holds authority
    go: bool = True  # False: halted before this step (the previous one was the last)
    observed_at: float = 0.0  # loop clock (s) when this step's observation was taken
    paused_s: float = 0.0  # of the time since, what hooks spent holding the simulated cell still (s)
    command_stamp: float = 0.0  # the operator's command's send time (s, shared monotonic clock), when it acts


@dataclass(frozen=True)
class StepDone:
    """One control step after env.step, as the hooks see and amend it."""

    episode: int
    t: int  # steps taken, this one included
    authority: str
    state: np.ndarray  # (S,) before the step
    base: object  # BaseAction before the step
    pobs: np.ndarray  # (D,) policy observation before the step
    policy_action: np.ndarray  # (A,) in the learner's action space
    proposal: np.ndarray  # (4,) handed to Π_C
    projection: object  # hil.safety.Projection
    obs: dict  # after the step, as the actor receives it
    reward: float
    terminated: bool
    truncated: bool
    record: object  # hil.cell.CellStepInfo
    success: bool  # the evaluator's verdict
    checkpoint_version: int
    cell_time_s: float
    quota_hit: bool = False
    classifier_prob: float = -1.0
    next_base: object = None  # BaseAction after the step
    next_pobs: np.ndarray | None = None
    sent: np.ndarray | None = None  # what the controller received, when not `projection.sent` (shadow)
    action_age_s: float = 0.0  # observation → send, less the hooks' pauses of the simulated cell (s)
    queue_delay_s: float = 0.0  # command ready (policy output, operator send) → send (s)
    # A sparse block (HIL-SERL): the classifier's first success ends the learner's episode; the
    # cell's goes on to its own end for the evaluator, and its later steps are not the learner's.
    learner_terminal: bool = False
    after_learner_end: bool = False

    @property
    def frames(self) -> dict[str, np.ndarray]:
        return {k: v for k, v in self.obs.items() if k != "state"}


@dataclass(frozen=True)
class EpisodeEnd:
    actor: str
    episode: int
    seed: int | None
    steps: int
    success: bool
    verdict_reason: str
    ret: float
    versions: tuple[int, ...]
    params: dict
    takeovers: int
    operator_steps: int
    estop_steps: int
    reward_version: str
    cell_time_s: float
    last_prob: float = -1.0
    reward_events: tuple = ()
    reset_state: str = ""
    quarantined: bool = False
    halted: bool = False

    def record(self) -> EpisodeRecord:
        return EpisodeRecord(self.actor, self.episode, self.seed, self.params.get("slice", ""), self.steps,
                             self.success, self.verdict_reason, self.ret, sorted(self.versions), self.params,
                             self.takeovers, self.operator_steps, self.estop_steps, self.reward_version,
                             self.reset_state, self.quarantined)


class ActorHook:
    """No-op defaults: a collaborator overrides the calls it needs."""

    RANK: dict[str, int] = {}  # call name → position (lower first); 50 where not given

    def begin(self, start: EpisodeStart) -> EpisodeStart:
        return start

    def before(self, step: StepStart) -> StepStart:
        return step

    def after(self, step: StepDone) -> StepDone:
        return step

    def end(self, end: EpisodeEnd) -> EpisodeEnd:
        return end


class Hooks(ActorHook):
    """The actor's hooks in order; a stopped step (go False) stops the chain."""

    def __init__(self, hooks: Sequence[ActorHook] = ()) -> None:
        self.hooks = tuple(hooks)
        self._order = {call: sorted(self.hooks, key=lambda h: h.RANK.get(call, 50))
                       for call in ("begin", "before", "after", "end")}

    def find(self, kind: type) -> object | None:
        return next((h for h in self.hooks if isinstance(h, kind)), None)

    def begin(self, start: EpisodeStart) -> EpisodeStart:
        for h in self._order["begin"]:
            start = h.begin(start)
        return start

    def before(self, step: StepStart) -> StepStart:
        for h in self._order["before"]:
            step = h.before(step)
            if not step.go:
                break
        return step

    def after(self, step: StepDone) -> StepDone:
        for h in self._order["after"]:
            step = h.after(step)
        return step

    def end(self, end: EpisodeEnd) -> EpisodeEnd:
        for h in self._order["end"]:
            end = h.end(end)
        return end


@dataclass
class Events:
    """The actor's timeline: `emit` logs a typed event, writes it to the open episode's
    MCAP file (when one is open) and publishes it on `events/<actor>` (with a transport)."""

    actor: str
    transport: object | None = None
    keys: object | None = None
    writer: object | None = None  # the recorder opens and closes it
    log: list = field(default_factory=list)
    # Records emitted between episodes (an E-stop's clear and its human charge): written into the
    # next episode's file when the recorder opens it, so the report charges them.
    pending: list = field(default_factory=list)

    def emit(self, records: Sequence, t_ns: int | None = None, record: bool = True, defer: bool = False) -> None:
        """`record` False: log and publish only. `defer`: with no file open (between episodes),
        keep them for the next episode's file."""
        for rec in records:
            self.log.append(rec)
            if record and self.writer is not None:
                self.writer.write_event(rec, int(rec.cell_time_s * 1e9) if t_ns is None else t_ns)
            elif record and defer:
                self.pending.append(rec)
            if self.transport is not None:
                self.transport.publish(self.keys.events(self.actor), encode_event(rec))

    def flush_pending(self) -> None:
        """Write the between-episodes records into the file just opened, at its start."""
        if self.writer is not None:
            for rec in self.pending:
                self.writer.write_event(rec, 0)
            self.pending = []

