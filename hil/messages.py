"""Typed messages of a block and their wire specs (one record = one zenoh payload).

Shapes: n transitions per batch, D = observation size, A = action size.

The operator's messages (`operator/<actor>` and `state/<actor>`) are in `hil.window_messages`
and re-exported here; decoding only checks that a payload is well formed.
(The typed events on `events/<proc>`, which are also MCAP records, are in `hil.events`.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hil.codec import CodecError, MessageSpec, TensorSpec, decode, encode

__all__ = ["first_seq", "supervisor_message", "TransitionBatch", "Ack", "Heartbeat", "CheckpointMessage", "TrainingFreeze", "KeeperAck", "Halt",
           "transition_spec", "MAX_BATCH", "KINDS", "ROLES", "ALLOWED_ROLES", "OperatorMessage", "ActorState"]

# The operator's side (`operator/<actor>`, `state/<actor>`) is in hil.window_messages; re-exported.
from hil.window_messages import (ALLOWED_ROLES, KINDS, ROLES, ActorState, OperatorMessage,  # noqa: E402
                                 first_seq, supervisor_message)

MAX_BATCH = 4096
_FLAGS = ("terminated", "truncated", "intervened", "success")


def transition_spec(obs_dim: int, act_dim: int) -> MessageSpec:
    f32, u8, i64 = "float32", "uint8", "int64"
    tensors = {
        "obs": TensorSpec(f32, ("n", obs_dim)),
        "next_obs": TensorSpec(f32, ("n", obs_dim)),
        "action": TensorSpec(f32, ("n", act_dim)),
        "reward": TensorSpec(f32, ("n",)),
        "episode": TensorSpec(i64, ("n",)),
        "step": TensorSpec(i64, ("n",)),
        **{k: TensorSpec(u8, ("n",)) for k in _FLAGS},
    }
    return MessageSpec("transitions", tensors, ("actor", "seq", "checkpoint_version"), {"n": MAX_BATCH})


@dataclass(frozen=True)
class TransitionBatch:
    """n transitions of one actor. `action` is in the learner's action space (δa in residual
    mode); (actor, episode, step) identifies a transition for de-duplication."""

    actor: str
    seq: int
    checkpoint_version: int
    obs: np.ndarray  # (n, D) float32
    next_obs: np.ndarray  # (n, D) float32
    action: np.ndarray  # (n, A) float32
    reward: np.ndarray  # (n,) float32
    terminated: np.ndarray  # (n,) uint8
    truncated: np.ndarray  # (n,) uint8
    intervened: np.ndarray  # (n,) uint8
    success: np.ndarray  # (n,) uint8, the evaluator's verdict after the step
    episode: np.ndarray  # (n,) int64
    step: np.ndarray  # (n,) int64
    sent_at: float = 0.0  # sender's wall clock (s) at publish: transport latency and data age
    reward_version: str = ""  # hash of the reward spec the rewards were computed under
    encoder: str = ""  # sha256 of the frozen image encoder whose features obs carry (hil.vision); "" = none

    def __len__(self) -> int:
        return int(self.reward.shape[0])

    def to_bytes(self) -> bytes:
        tensors = {k: getattr(self, k) for k in ("obs", "next_obs", "action", "reward", "episode", "step", *_FLAGS)}
        return encode("transitions", {"actor": self.actor, "seq": self.seq, "sent_at": self.sent_at,
                                      "checkpoint_version": self.checkpoint_version,
                                      "reward_version": self.reward_version, "encoder": self.encoder}, tensors)

    @classmethod
    def from_bytes(cls, payload: bytes, obs_dim: int, act_dim: int, max_bytes: int = 64 << 20) -> "TransitionBatch":
        msg = decode(payload, transition_spec(obs_dim, act_dim), max_bytes)
        m, t = msg.meta, msg.tensors
        for k in ("obs", "next_obs", "action", "reward"):
            if not np.all(np.isfinite(t[k])):
                raise CodecError("nonfinite", f"{k} holds NaN/inf")
        return cls(str(m["actor"]), int(m["seq"]), int(m["checkpoint_version"]), **t,
                   sent_at=float(m.get("sent_at", 0.0)), reward_version=str(m.get("reward_version", "")),
                   encoder=str(m.get("encoder", "")))


_ACK = MessageSpec("ack", {}, ("learner", "persisted", "arrived", "updates", "received", "covered"))
_HEARTBEAT = MessageSpec("heartbeat", {}, ("proc", "role", "counters"))
_CHECKPOINT = MessageSpec("checkpoint", None, ("version", "architecture"))


@dataclass(frozen=True)
class Ack:
    """The learner's word: what it has persisted (safe to forget) and how far it is."""

    learner: str  # incarnation id: changes when the learner restarts
    persisted: dict[str, int]  # actor → highest seq s with 1..s all on disk (safe to forget)
    arrived: dict[str, int]  # actor → highest seq s with 1..s all in memory (no need to re-send)
    received: int  # transitions accepted (after de-duplication)
    updates: int  # critic updates done
    covered: float = 0.0  # transitions its updates pay for: warmup + updates / UTD (actors' flow control)

    def to_bytes(self) -> bytes:
        return encode("ack", {"learner": self.learner, "persisted": self.persisted, "arrived": self.arrived,
                              "received": self.received, "updates": self.updates, "covered": self.covered})

    @classmethod
    def from_bytes(cls, payload: bytes) -> "Ack":
        m = decode(payload, _ACK).meta
        try:
            ack = cls(str(m["learner"]), {str(k): int(v) for k, v in dict(m["persisted"]).items()},
                      {str(k): int(v) for k, v in dict(m["arrived"]).items()}, int(m["received"]), int(m["updates"]),
                      float(m["covered"]))
        except (TypeError, ValueError) as exc:
            raise CodecError("bad_meta", str(exc)) from exc
        if not math.isfinite(ack.covered):
            raise CodecError("nonfinite", "covered holds NaN/inf")
        return ack


@dataclass(frozen=True)
class Heartbeat:
    proc: str
    role: str
    counters: dict[str, Any]

    def to_bytes(self) -> bytes:
        return encode("heartbeat", {"proc": self.proc, "role": self.role, "counters": self.counters})

    @classmethod
    def from_bytes(cls, payload: bytes) -> "Heartbeat":
        m = decode(payload, _HEARTBEAT).meta
        return cls(str(m["proc"]), str(m["role"]), dict(m["counters"]))


@dataclass(frozen=True)
class CheckpointMessage:
    """Policy weights (float32 tensors) + a monotonically increasing version."""

    version: int
    architecture: dict[str, Any]
    weights: dict[str, np.ndarray]
    published_at: float = 0.0  # sender's clock, for swap-latency measurement

    def to_bytes(self) -> bytes:
        return encode("checkpoint", {"version": self.version, "architecture": self.architecture,
                                     "published_at": self.published_at}, self.weights)

    @classmethod
    def from_bytes(cls, payload: bytes, max_bytes: int = 64 << 20) -> "CheckpointMessage":
        msg = decode(payload, _CHECKPOINT, max_bytes)
        m = msg.meta
        return cls(int(m["version"]), dict(m["architecture"]), msg.tensors, float(m.get("published_at", 0.0)))


_FREEZE = MessageSpec("freeze", {}, ("actor", "seq", "frozen", "reason"))


@dataclass(frozen=True)
class TrainingFreeze:
    """An actor's reward-ambiguity hold on policy updates (frozen) or its release after
    adjudication; the learner updates only while no actor holds one."""

    actor: str
    seq: int
    frozen: bool
    reason: str

    def to_bytes(self) -> bytes:
        return encode("freeze", {"actor": self.actor, "seq": self.seq, "frozen": self.frozen, "reason": self.reason})

    @classmethod
    def from_bytes(cls, payload: bytes) -> "TrainingFreeze":
        m = decode(payload, _FREEZE, max_bytes=64 * 1024).meta
        return cls(str(m["actor"]), int(m["seq"]), bool(m["frozen"]), str(m["reason"]))


_KEEPER = MessageSpec("keeper", {}, ("metered", "budget_left"))


@dataclass(frozen=True)
class KeeperAck:
    """The keeper's word to the actors: every tick up to metered[actor] is on the meters, and
    an actor may charge ticks up to leases[actor] (`hil.budgets.lease`; an actor not named may
    run one tick past metered, the rule before leases). budget_left is the smallest fraction
    left over all meters (for the operator's window). seq grows with every ack of the keeper
    (from the wall-clock µs, so a restarted keeper's go on): an actor ignores, and counts, an
    ack whose seq is not above the last it took."""

    metered: dict[str, int]
    budget_left: float
    leases: dict[str, int] = field(default_factory=dict)
    seq: int = 0

    def lease(self, actor: str) -> int:
        return self.leases[actor] if actor in self.leases else self.metered.get(actor, 0) + 1

    def to_bytes(self) -> bytes:
        return encode("keeper", {"metered": self.metered, "budget_left": self.budget_left, "leases": self.leases,
                                 "seq": self.seq})

    @classmethod
    def from_bytes(cls, payload: bytes) -> "KeeperAck":
        m = decode(payload, _KEEPER, max_bytes=64 * 1024).meta
        try:
            return cls({str(k): int(v) for k, v in dict(m["metered"]).items()}, float(m["budget_left"]),
                       {str(k): int(v) for k, v in dict(m.get("leases", {})).items()}, int(m.get("seq", 0)))
        except (TypeError, ValueError) as exc:
            raise CodecError("bad_meta", f"keeper ack: {exc}") from exc


_HALT = MessageSpec("halt", {}, ("by", "reason"))


@dataclass(frozen=True)
class Halt:
    by: str  # "keeper" | "launcher"
    reason: str  # e.g. "meter env_steps reached its limit (12000 ≥ 12000 steps)" or "complete"
    meter: str = ""
    used: float = 0.0
    limit: float = 0.0

    def to_bytes(self) -> bytes:
        return encode("halt", {"by": self.by, "reason": self.reason, "meter": self.meter, "used": self.used,
                               "limit": self.limit})

    @classmethod
    def from_bytes(cls, payload: bytes) -> "Halt":
        m = decode(payload, _HALT, max_bytes=64 * 1024).meta
        return cls(str(m["by"]), str(m["reason"]), str(m.get("meter", "")), float(m.get("used", 0.0)),
                   float(m.get("limit", 0.0)))
