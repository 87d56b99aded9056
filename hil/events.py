"""Typed events of a block: authority transitions and human-time charges.

The same record is an MCAP message (topic `/hil/authority`, `/hil/charge`), a zenoh
payload on `events/<proc>` and, later, a budget meter's input. Times: `cell_time_s`
is the episode's cell clock (step × control period), `wall_time` the sender's
`time.time()`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from hil.codec import MessageSpec, decode, encode

__all__ = ["AUTHORITY_EVENTS", "AuthorityEvent", "HumanCharge", "RewardEvent", "ResetEvent", "ResetRecord", "StepCharge", "StepCharges", "ControlEvent", "Event",
           "encode_event", "decode_event"]

# One event per transition of the authority timeline, plus E-stop, labels
# and rejected operator messages, which belong on the same audited timeline.
AUTHORITY_EVENTS = (
    "intervention_request", "controller_acceptance", "policy_queue_purge", "human_recovery",
    "handback_request", "handback_approval", "estop", "estop_clear", "label", "rejected", "reply_timeout",
    "takeover_continues",  # an episode ended under a person's takeover: they still hold authority
)


@dataclass(frozen=True)
class AuthorityEvent:
    actor: str
    episode: int
    step: int  # the control step at whose boundary the event took effect
    kind: str  # one of AUTHORITY_EVENTS
    role: str  # role of the person (or "actor" for the actor's own acceptance/approval)
    sender: str
    seq: int  # the operator message's sequence number (-1 for actor-side events)
    stamp: float  # the operator message's wall stamp (s), or the actor's clock
    wall_time: float  # when the actor processed it (s)
    cell_time_s: float
    detail: str = ""


@dataclass(frozen=True)
class HumanCharge:
    """Human time spent by role, in cell time (what a real cell would cost)."""

    actor: str
    episode: int
    role: str
    seconds: float
    reason: str  # "takeover" | "label" | "estop_clear" | ...
    cell_time_s: float


@dataclass(frozen=True)
class RewardEvent:
    """A reward-ambiguity event: a classifier probability inside the ambiguity band, or a
    classifier/evaluator conflict at episode end."""

    actor: str
    episode: int
    step: int
    kind: str  # "ambiguity_band" | "episode_conflict"
    probability: float
    evaluator_success: bool
    disagreement_rate: float  # rolling, over RewardConfig.disagreement_window steps
    cell_time_s: float


@dataclass(frozen=True)
class ResetEvent:
    actor: str
    episode: int
    src: str
    dst: str
    owner: str  # owner of the robot in `dst`
    reason: str
    cell_time_s: float


@dataclass(frozen=True)
class ResetRecord:
    """One reset, as the ledger counts it (durations in cell time, s)."""

    actor: str
    episode: int  # the episode that ended in this reset
    state: str
    owner: str
    reason: str
    duration_s: float
    outcome: str  # "completed" or the failure action taken
    success: bool  # completion evidence passed
    manual_contact: bool
    replaced_parts: int
    quarantined: bool  # the episode's transitions were kept out of replay
    initial_state_shift: bool  # a manual adjustment moved the next initial-state distribution
    human_s: float  # person time spent on it (reset role)


@dataclass(frozen=True)
class ControlEvent:
    """A change to the controller or the calibration outside the policy: a gain-schedule
    switch, an instability fallback to the approved gains, a calibration probe's result."""

    actor: str
    episode: int
    step: int
    kind: str  # "gain_fallback" | "gain_schedule" | "calibration_probe" | "part_probe"
    detail: str
    cell_time_s: float


@dataclass(frozen=True)
class StepCharge:
    """What one control step costs, for the budget keeper's meters (one per step, in order)."""

    actor: str
    tick: int  # per-actor step counter across episodes, from 1
    episode: int
    step: int  # step within the episode, from 1
    period_s: float  # cell time of the step
    force_n: float
    contact_onset: bool  # the wrist force rose above 2 N this step
    supervised: bool  # an operator watched this step (the supervision shift)
    deadline_miss: bool  # Π_C rejected a stale action


@dataclass(frozen=True)
class StepCharges:
    """Consecutive step charges of one actor in one message: under a lease an actor sends its
    charges in groups (`hil.actors.metering`), so that metering costs a publish per group."""

    actor: str
    charges: tuple[StepCharge, ...]

    def __post_init__(self) -> None:
        rows = tuple(c if isinstance(c, StepCharge) else StepCharge(**c) for c in self.charges)
        if not rows or any(c.actor != self.actor for c in rows):
            raise TypeError("step charges must be non-empty and all of the named actor")
        object.__setattr__(self, "charges", rows)


_EVENT = MessageSpec("event", {}, ("type", "record"))
_TYPES = {"AuthorityEvent": AuthorityEvent, "HumanCharge": HumanCharge, "RewardEvent": RewardEvent,
          "ResetEvent": ResetEvent, "ResetRecord": ResetRecord, "StepCharge": StepCharge, "StepCharges": StepCharges, "ControlEvent": ControlEvent}
Event = AuthorityEvent | HumanCharge | RewardEvent | ResetEvent | ResetRecord | StepCharge | StepCharges | ControlEvent


def encode_event(record: "Event") -> bytes:
    return encode("event", {"type": type(record).__name__, "record": asdict(record)})


def decode_event(payload: bytes) -> "Event":
    from hil.codec import CodecError

    m = decode(payload, _EVENT, max_bytes=64 * 1024).meta
    cls = _TYPES.get(str(m["type"]))
    if cls is None or not isinstance(m["record"], dict):
        raise CodecError("bad_event", f"unknown event type {m['type']!r}")
    try:
        return cls(**m["record"])
    except TypeError as exc:
        raise CodecError("bad_event", str(exc)) from exc
