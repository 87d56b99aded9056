"""The operator protocol (DESIGN §6): messages on `operator/<actor>` and `state/<actor>`.

Every operator message carries the sender, a per-sender sequence number, a wall-clock
stamp (s, `time.time()` on the sender) and the sender's role. Whether a message is
stale or out of order is decided by the receiving actor (`hil.actors.authority`),
not here; this module only checks that a payload is well formed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hil.codec import CodecError, MessageSpec, TensorSpec, decode, encode

__all__ = ["KINDS", "ROLES", "ALLOWED_ROLES", "OperatorMessage", "ActorState"]

# watch: "I have seen state `reply_to` and have nothing to do" (lets a lockstep actor go on).
KINDS = ("watch", "takeover", "action", "handback", "label", "estop", "estop_clear")
ROLES = ("dataset_source", "reward_labeler", "supervisor", "intervention_actor", "safety_operator")
# Which roles may send which kind. E-stop is anyone's; only the safety operator clears it.
ALLOWED_ROLES: dict[str, frozenset[str]] = {
    "watch": frozenset(ROLES),
    "takeover": frozenset({"supervisor", "intervention_actor"}),
    "action": frozenset({"supervisor", "intervention_actor", "dataset_source"}),
    "handback": frozenset({"supervisor", "intervention_actor"}),
    "label": frozenset({"reward_labeler", "supervisor"}),
    "estop": frozenset(ROLES),
    "estop_clear": frozenset({"safety_operator"}),
}

_OPERATOR = MessageSpec("operator", {}, ("sender", "seq", "stamp", "role", "kind", "reply_to", "action", "label"))


@dataclass(frozen=True)
class OperatorMessage:
    sender: str  # operator process id, e.g. "op-a0"
    seq: int  # per sender, strictly increasing
    stamp: float  # sender wall clock (s)
    role: str  # one of ROLES
    kind: str  # one of KINDS
    reply_to: int = -1  # the actor step whose state this answers (lockstep), -1 = unsolicited
    action: tuple[float, float, float, float] | None = None  # normalized (4,), kind "action"
    label: str = ""  # "success" | "failure", kind "label"

    def to_bytes(self) -> bytes:
        return encode("operator", {"sender": self.sender, "seq": self.seq, "stamp": self.stamp, "role": self.role,
                                   "kind": self.kind, "reply_to": self.reply_to,
                                   "action": list(self.action) if self.action is not None else None,
                                   "label": self.label})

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
            if not isinstance(action, list) or len(action) != 4:
                raise CodecError("bad_action", "an action message needs 4 numbers")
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
            return cls(str(m["sender"]), int(m["seq"]), float(m["stamp"]), role, kind, int(m["reply_to"]),
                       action, label)  # type: ignore[arg-type]
        except (TypeError, ValueError) as exc:
            raise CodecError("bad_meta", str(exc)) from exc


_STATE_META = ("actor", "episode", "step", "phase", "authority", "estop", "force_n", "stamp")
_VECTORS = {"state": TensorSpec("float32", (25,)), "true_state": TensorSpec("float32", (25,))}
_IMAGE = TensorSpec("uint8", ("h", "w", 3))
# One spec per camera set a state may carry: none, front, wrist, both.
_STATE_SPECS = {cams: MessageSpec("actor_state", {**_VECTORS, **{c: _IMAGE for c in cams}}, _STATE_META,
                                  {"h": 256, "w": 256})
                for cams in ((), ("front",), ("wrist",), ("front", "wrist"))}


@dataclass(frozen=True)
class ActorState:
    """What a supervisor sees after step `step` of an episode (0 = just reset).

    `state` is the policy's view (25,) float32; `true_state` the same layout with the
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

    def to_bytes(self) -> bytes:
        return encode("actor_state", {"actor": self.actor, "episode": self.episode, "step": self.step,
                                      "phase": self.phase, "authority": self.authority, "estop": self.estop,
                                      "force_n": self.force_n, "stamp": self.stamp},
                      {"state": self.state.astype(np.float32), "true_state": self.true_state.astype(np.float32),
                       **self.images})

    @classmethod
    def from_bytes(cls, payload: bytes) -> "ActorState":
        cams = tuple(c for c in ("front", "wrist") if f'"{c}"'.encode() in payload[:4096])
        msg = decode(payload, _STATE_SPECS.get(cams, _STATE_SPECS[()]), max_bytes=1 << 20)
        m = msg.meta
        return cls(str(m["actor"]), int(m["episode"]), int(m["step"]), str(m["phase"]), str(m["authority"]),
                   bool(m["estop"]), float(m["force_n"]), float(m["stamp"]), msg.tensors["state"],
                   msg.tensors["true_state"], {c: msg.tensors[c] for c in cams})
