"""The messages between an actor and its operator (`operator/<actor>`, `state/<actor>`).

An operator message carries the sender, a per-sender sequence number, a wall-clock stamp (s,
`time.time()` on the sender) and the sender's role; whether one is stale or out of order is
decided by the receiving actor (`hil.actors.authority`). An actor state is what the
supervisor's window draws: the state vectors, camera images and marks, the proposal and what
was sent. Decoding only checks that a payload is well formed. Re-exported by `hil.messages`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from hil.codec import CodecError, MessageSpec, TensorSpec, decode, encode

__all__ = ["KINDS", "ROLES", "ALLOWED_ROLES", "MAX_VIEW_PX", "OperatorMessage", "ActorState", "first_seq",
           "supervisor_message"]

MAX_NOTICES = 8  # an actor state's notices for the window
MAX_ACTION_DIM = 32  # an operator's action: the cell's 4, or a stock env's Box (flattened)
MAX_STATE_DIM = 4096  # an actor state's vector: the cell's 25, or a stock env's state

# watch: "I have seen state `reply_to` and have nothing to do" (lets a lockstep actor go on).
# hold: "I hold authority and command no motion now" (a person at the window with no key held).
KINDS = ("watch", "takeover", "action", "hold", "handback", "label", "estop", "estop_clear")


def supervisor_message(sender: str, seq: int, stamp: float, kind: str, reply_to: int, action=None) -> "OperatorMessage":
    """A scripted supervisor's message (role "supervisor"), its action as a tuple of floats."""
    return OperatorMessage(sender, seq, stamp, "supervisor", kind, reply_to,
                           tuple(float(v) for v in action) if action is not None else None)


def first_seq() -> int:
    """Where an operator's message numbers start: microseconds since the epoch, so that a
    restarted operator's numbers lie after its predecessor's (the actor refuses any number
    not above the last it took from that sender)."""
    return time.time_ns() // 1000
ROLES = ("dataset_source", "reward_labeler", "supervisor", "intervention_actor", "safety_operator")
# Which roles may send which kind. E-stop is anyone's; only the safety operator clears it.
ALLOWED_ROLES: dict[str, frozenset[str]] = {
    "watch": frozenset(ROLES),
    "takeover": frozenset({"supervisor", "intervention_actor"}),
    "hold": frozenset({"supervisor", "intervention_actor"}),
    "action": frozenset({"supervisor", "intervention_actor", "dataset_source"}),
    "handback": frozenset({"supervisor", "intervention_actor"}),
    "label": frozenset({"reward_labeler", "supervisor"}),
    "estop": frozenset(ROLES),
    "estop_clear": frozenset({"safety_operator"}),
}

MAX_VIEW_PX = 256  # the cell's offscreen buffer, and the state spec's image limit

_OPERATOR = MessageSpec("operator", {}, ("sender", "seq", "stamp", "role", "kind", "reply_to", "action", "label"))


@dataclass(frozen=True)
class OperatorMessage:
    sender: str  # operator process id, e.g. "op-a0"
    seq: int  # per sender, strictly increasing
    stamp: float  # sender wall clock (s)
    role: str  # one of ROLES
    kind: str  # one of KINDS
    reply_to: int = -1  # the actor step whose state this answers (lockstep), -1 = unsolicited
    action: tuple[float, ...] | None = None  # normalized: the cell's (4,) or a stock env's (n,), kind "action"
    label: str = ""  # "success" | "failure", kind "label"
    view: int = 0  # camera images of this size (px, square) wanted in the actor's states; 0 = none

    def to_bytes(self) -> bytes:
        return encode("operator", {"sender": self.sender, "seq": self.seq, "stamp": self.stamp, "role": self.role,
                                   "kind": self.kind, "reply_to": self.reply_to,
                                   "action": list(self.action) if self.action is not None else None,
                                   "label": self.label, "view": self.view})

    @classmethod
    def from_bytes(cls, payload: bytes) -> "OperatorMessage":
        m = decode(payload, _OPERATOR, max_bytes=64 * 1024).meta
        kind, role = str(m["kind"]), str(m["role"])
        if kind not in KINDS:
            raise CodecError("bad_kind", f"operator message kind {kind!r}")
        if role not in ROLES:
            raise CodecError("bad_role", f"operator role {role!r}")
        action = m["action"]
        if kind == "action":
            if not isinstance(action, list) or not 1 <= len(action) <= MAX_ACTION_DIM:
                raise CodecError("bad_action", f"an action message needs 1..{MAX_ACTION_DIM} numbers (the cell's 4)")
            try:
                action = tuple(float(v) for v in action)
            except (TypeError, ValueError) as exc:
                raise CodecError("bad_action", str(exc)) from exc
            if not all(math.isfinite(v) for v in action):
                raise CodecError("nonfinite", "operator action holds NaN/inf")
        else:
            action = None
        label = str(m["label"])
        if kind == "label" and label not in ("success", "failure"):
            raise CodecError("bad_label", f"label must be success or failure, got {label!r}")
        try:
            view = int(m.get("view", 0))
            if not 0 <= view <= MAX_VIEW_PX:
                raise ValueError(f"view {view} px is outside 0..{MAX_VIEW_PX}")
            return cls(str(m["sender"]), int(m["seq"]), float(m["stamp"]), role, kind, int(m["reply_to"]),
                       action, label, view)  # type: ignore[arg-type]
        except (TypeError, ValueError) as exc:
            raise CodecError("bad_meta", str(exc)) from exc


_STATE_META = ("actor", "episode", "step", "phase", "authority", "estop", "force_n", "stamp")
# The cell's states are 25 long (hil.cell.layout); a stock env's its own length (both the same).
_VECTORS = {"state": TensorSpec("float32", ("n",)), "true_state": TensorSpec("float32", ("n",))}
_IMAGE = TensorSpec("uint8", ("h", "w", 3))
# One spec per camera set a state may carry: none, front, wrist, both.
_STATE_SPECS = {cams: MessageSpec("actor_state", {**_VECTORS, **{c: _IMAGE for c in cams}}, _STATE_META,
                                  {"h": 256, "w": 256, "n": MAX_STATE_DIM})
                for cams in ((), ("front",), ("wrist",), ("front", "wrist"))}


@dataclass(frozen=True)
class ActorState:
    """What a supervisor sees after step `step` of an episode (0 = just reset).

    `state` is the policy's view (25,) float32 (a stock env's own length); `true_state` the same layout with the
    fixture at its true pose (what a person looking at the cell sees)."""

    actor: str
    episode: int
    step: int
    phase: str
    authority: str  # "policy" | "operator" | "estop"
    estop: bool
    force_n: float
    stamp: float
    state: np.ndarray
    true_state: np.ndarray
    images: dict[str, np.ndarray] = field(default_factory=dict)  # camera → (H, W, 3) uint8, when the cell has cameras
    # The action interface a correction goes through: the base action of this step (4,) and
    # the residual's α here (a correction base + α·δa, δa ∈ [−1, 1], is one the policy can
    # express); alpha < 0 when the actor is not in residual mode (any action in [−1, 1]).
    base_action: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)
    alpha: float = -1.0
    # For the supervisor's window (filled while an operator asks for a view): the previous step's
    # proposal (what the policy asked for) and the action sent after Π_C and authority, both
    # normalized (4,); the wrist force that trips a protective stop (N); and per camera image,
    # where the calibration's hole estimate and the tool point lie ({cam: {name: (u, v)}}, px).
    proposal: tuple[float, ...] = ()
    sent: tuple[float, ...] = ()
    force_limit_n: float = 0.0
    marks: dict[str, dict[str, tuple[float, float]]] = field(default_factory=dict)
    # What the actor refused or ended lately, in words, newest last (the window shows them).
    notices: tuple[str, ...] = ()

    def to_bytes(self) -> bytes:
        return encode("actor_state", {"actor": self.actor, "episode": self.episode, "step": self.step,
                                      "phase": self.phase, "authority": self.authority, "estop": self.estop,
                                      "force_n": self.force_n, "stamp": self.stamp,
                                      "base_action": [float(v) for v in self.base_action], "alpha": self.alpha,
                                      "proposal": [float(v) for v in self.proposal],
                                      "sent": [float(v) for v in self.sent], "force_limit_n": self.force_limit_n,
                                      "marks": {c: {k: [float(u), float(v)] for k, (u, v) in d.items()}
                                                for c, d in self.marks.items()},
                                      "notices": list(self.notices)},
                      {"state": self.state.astype(np.float32), "true_state": self.true_state.astype(np.float32),
                       **self.images})

    @classmethod
    def from_bytes(cls, payload: bytes) -> "ActorState":
        cams = tuple(c for c in ("front", "wrist") if f'"{c}"'.encode() in payload[:4096])
        msg = decode(payload, _STATE_SPECS.get(cams, _STATE_SPECS[()]), max_bytes=1 << 20)
        m = msg.meta
        try:
            base = tuple(float(v) for v in m.get("base_action", (0.0,) * 4))
            alpha = float(m.get("alpha", -1.0))
        except (TypeError, ValueError) as exc:
            raise CodecError("bad_meta", str(exc)) from exc
        if not 1 <= len(base) <= MAX_ACTION_DIM or not all(math.isfinite(v) for v in (*base, alpha)):
            raise CodecError("bad_meta", f"base_action must be 1..{MAX_ACTION_DIM} finite numbers and alpha finite")
        proposal, sent, limit, marks = _view_meta(m, cams, len(base))
        notices = m.get("notices", [])
        if not (isinstance(notices, list) and len(notices) <= MAX_NOTICES
                and all(isinstance(n, str) and len(n) <= 300 for n in notices)):
            raise CodecError("bad_meta", f"notices must be at most {MAX_NOTICES} strings of ≤ 300 characters")
        return cls(str(m["actor"]), int(m["episode"]), int(m["step"]), str(m["phase"]), str(m["authority"]),
                   bool(m["estop"]), float(m["force_n"]), float(m["stamp"]), msg.tensors["state"],
                   msg.tensors["true_state"], {c: msg.tensors[c] for c in cams}, base, alpha, proposal, sent, limit,
                   marks, tuple(notices))


def _view_meta(m: dict, cams: tuple[str, ...], act_dim: int = 4):
    """The supervisor-view fields of a state's meta, checked: () or `act_dim` finite numbers for
    each action, a finite limit, and marks only for cameras the state carries (2 finite numbers each)."""
    try:
        proposal = tuple(float(v) for v in m.get("proposal", ()))
        sent = tuple(float(v) for v in m.get("sent", ()))
        limit = float(m.get("force_limit_n", 0.0))
        raw = m.get("marks", {})
        if not isinstance(raw, dict) or not set(raw) <= set(cams):
            raise ValueError("marks must be keyed by cameras the state carries")
        marks = {}
        for cam, points in raw.items():
            if not isinstance(points, dict) or len(points) > 8:
                raise ValueError(f"marks[{cam!r}] must be a small table of points")
            marks[cam] = {str(k): (float(uv[0]), float(uv[1])) for k, uv in points.items() if len(uv) == 2}
    except (TypeError, ValueError, IndexError, KeyError) as exc:
        raise CodecError("bad_meta", str(exc)) from exc
    values = (*proposal, *sent, limit, *(c for d in marks.values() for uv in d.values() for c in uv))
    if len(proposal) not in (0, act_dim) or len(sent) not in (0, act_dim) or not all(math.isfinite(v) for v in values):
        raise CodecError("bad_meta", f"proposal and sent must be {act_dim} finite numbers (or absent), the rest finite")
    return proposal, sent, limit, marks
