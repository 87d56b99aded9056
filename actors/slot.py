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
    def __init__(self, obs_dim: int, act_dim: int, max_bytes: int, policy: PolicyNet | None = None,
                 version: int = 0) -> None:
        self.obs_dim, self.act_dim, self.max_bytes = obs_dim, act_dim, max_bytes
        self.policy, self.version = policy, version
        self.rejections = Rejections("actor")  # the actor's one count of refused messages, by reason
        self.inbox: Inbox[CheckpointMessage] = Inbox(lambda p: CheckpointMessage.from_bytes(p, max_bytes),
                                                     self.rejections)
        self.stale = 0
        self.swaps: list[tuple[int, float]] = []  # (version, publish→swap latency in s)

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
                newest = (policy_from_message(msg, self.obs_dim, self.act_dim), msg)
            except CodecError as exc:
                self.rejections.add(key, exc)
        if newest is None:
            return False
        self.policy, msg = newest
        self.version = msg.version
        self.swaps.append((msg.version, max(0.0, time.time() - msg.published_at) if msg.published_at else 0.0))
        return True
