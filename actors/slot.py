"""The actor's policy slot: holds the newest accepted checkpoint; swaps only at a step
boundary; rejects (and counts) older, repeated, out-of-order or malformed ones."""

from __future__ import annotations

import logging
import time

from hil.codec import CodecError, Rejections
from hil.inbox import Inbox
from hil.messages import CheckpointMessage
from hil.policy import PolicyNet, policy_from_message

__all__ = ["PolicySlot"]
log = logging.getLogger("hil.actor")


class PolicySlot:
    """`obs_dim` is what the policy sees; with `vision` (hil.vision.ImageFeatures) the actor
    computes image features and a checkpoint must name the same encoder (its sha256)."""

    def __init__(self, obs_dim: int, act_dim: int, max_bytes: int, policy: PolicyNet | None = None,
                 version: int = 0, vision=None) -> None:
        self.obs_dim, self.act_dim, self.max_bytes = obs_dim, act_dim, max_bytes
        self.vision = vision
        self.encoder_sha256 = vision.encoder.sha256 if vision is not None else ""
        self.policy, self.version = policy, version
        self.rejections = Rejections("actor")  # the actor's one count of refused messages, by reason
        self.inbox: Inbox[CheckpointMessage] = Inbox(lambda p: CheckpointMessage.from_bytes(p, max_bytes),
                                                     self.rejections)
        self.stale = 0
        self.swaps: list[tuple[int, float]] = []  # (version, publish→swap latency in s)

    def use_vision(self, vision) -> "PolicySlot":
        """The slot of an actor that computes image features (hil.vision.ImageFeatures, or None)."""
        self.vision = vision
        self.encoder_sha256 = vision.encoder.sha256 if vision is not None else ""
        return self

    def swap_if_newer(self) -> bool:
        """Call at a step boundary: take the newest valid checkpoint waiting, if any."""
        newest: tuple[PolicyNet, CheckpointMessage] | None = None
        for key, msg in self.inbox.drain_keyed():
            best = newest[1].version if newest else self.version
            if msg.version <= best:
                self.stale += 1
                log.info("rejected checkpoint v%d (have v%d)", msg.version, best)
                continue
            try:
                net = policy_from_message(msg, self.obs_dim, self.act_dim)
                if net.encoder_sha256 != self.encoder_sha256:
                    raise CodecError("encoder", f"checkpoint v{msg.version} was trained on encoder "
                                     f"{net.encoder_sha256[:12] or 'none'}, this actor runs "
                                     f"{self.encoder_sha256[:12] or 'none'}")
                newest = (net, msg)
            except CodecError as exc:
                self.rejections.add(key, exc)
        if newest is None:
            return False
        self.policy, msg = newest
        self.version = msg.version
        self.swaps.append((msg.version, max(0.0, time.time() - msg.published_at) if msg.published_at else 0.0))
        return True
