"""The actor's authority gate: who commands the cell at this control step.

Operator messages are validated in arrival order (well formed, not stale, in order per
sender, sent by a role allowed to send that kind); the valid ones are applied with
E-stop first. Every change is an `AuthorityEvent` on the actor's timeline:

    intervention_request → controller_acceptance → policy_queue_purge → human_recovery
    → handback_request → handback_approval

E-stop latches and revokes operator authority; only the safety-operator role clears
it. Human time is charged by role in cell time (`HumanCharge`).
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable

import numpy as np

from hil.codec import CodecError, Rejections
from hil.inbox import Inbox
from hil.config import OperatorConfig
from hil.events import AuthorityEvent, HumanCharge
from hil.messages import ALLOWED_ROLES, OperatorMessage

__all__ = ["AuthorityGate"]
log = logging.getLogger("hil.actor")


class AuthorityGate:
    """One per actor. Call `at(episode, step, cell_time)` then `poll()` at each step boundary,
    then `command()`; `drain_records()` hands the new events and charges to the recorder."""

    def __init__(self, actor_id: str, cfg: OperatorConfig, clock: Callable[[], float] = time.time) -> None:
        self.id, self.cfg, self.clock = actor_id, cfg, clock
        self.rejections = Rejections(f"actor {actor_id} operator inbox")
        self.inbox: Inbox[OperatorMessage] = Inbox(OperatorMessage.from_bytes, self.rejections)
        self.holder = "policy"  # "policy" | "operator"
        self.estop = False
        self.replied = -1  # highest state step an operator message answered (lockstep)
        self.counts: Counter[str] = Counter()
        self._last_seq: dict[str, int] = {}
        self._sender = ""
        self._role = ""
        self._action: np.ndarray | None = None
        self._action_stamp = 0.0
        self._recovered = False
        self._silent = 0  # steps in a row the holding operator sent no fresh command
        self._takeover_step = 0
        self._view_px, self._view_stamp = 0, 0.0  # the last view request (`wants_view`)
        self._records: list[AuthorityEvent | HumanCharge] = []
        self.episode, self.step, self.cell_time_s = 0, 0, 0.0

    # -- the step boundary -------------------------------------------------------------------------
    def at(self, episode: int, step: int, cell_time_s: float) -> None:
        if episode != self.episode:
            self.replied = -1
        self.episode, self.step, self.cell_time_s = episode, step, cell_time_s

    def poll(self, block_s: float = 0.0) -> bool:
        """Apply every waiting message (waiting up to block_s for the first). True when an
        authority-changing message (takeover, handback, E-stop) was applied."""
        valid = [m for m in (self._validate(msg) for msg in self.inbox.drain(block_s)) if m is not None]
        valid.sort(key=lambda m: m.kind != "estop")  # stable: E-stop first, the rest in order
        changed = False
        for msg in valid:
            changed |= self._apply(msg)
        return changed

    def wait_reply(self, step: int, timeout_s: float, resend: Callable[[], None] | None = None) -> bool:
        """Lockstep: block until an operator message answered state `step` (or time out).
        `resend` re-publishes the state every 0.25 s meanwhile (a subscriber may be joining)."""
        start = time.monotonic()
        last_send = start
        while self.replied < step:
            now = time.monotonic()
            if now - start >= timeout_s:
                self.counts["reply_timeouts"] += 1
                self._event("reply_timeout", "actor", "", -1, self.clock(), f"no reply to step {step}")
                return False
            if resend is not None and now - last_send > 0.25:
                last_send = now
                resend()
            self.poll(block_s=min(timeout_s - (now - start), 0.05))
        return True

    @property
    def action_stamp(self) -> float:
        """The send time (s) of the operator's command now in force."""
        return self._action_stamp

    def command(self) -> tuple[str, np.ndarray | None]:
        """("estop", None) | ("operator", action (4,)) | ("hold", None) | ("policy", None) for this step.
        "hold": the operator holds authority but sent no fresh command — the cell holds still,
        and after `silent_hold_steps` such steps in a row the takeover ends (operator silent)."""
        if self.estop:
            return "estop", None
        if self.holder == "operator":
            if self._action is None or self.clock() - self._action_stamp > self.cfg.deadline_s:
                self.counts["operator_hold_steps"] += 1
                self._silent += 1
                if self._silent >= self.cfg.silent_hold_steps:
                    self.counts["silent_releases"] += 1
                    self._release(f"operator silent for {self._silent} steps")
                return "hold", None  # never the policy's action, never a replay label
            self._silent = 0
            if not self._recovered:
                self._recovered = True
                self._event("human_recovery", self._role, self._sender, -1, self._action_stamp, "first operator action sent")
            return "operator", self._action
        return "policy", None

    def drain_records(self) -> list[AuthorityEvent | HumanCharge]:
        out, self._records = self._records, []
        return out

    def end_episode(self) -> None:
        """The episode ended under operator authority: the takeover ends with it (charged)."""
        if self.holder == "operator":
            self._release("episode end")

    # -- validation and effects ------------------------------------------------------------------
    def _validate(self, msg: OperatorMessage) -> OperatorMessage | None:
        self.replied = max(self.replied, msg.reply_to)
        now = self.clock()
        reason = ""
        if now - msg.stamp > self.cfg.deadline_s:
            reason = "stale"
        elif msg.stamp - now > self.cfg.deadline_s:
            reason = "future_stamp"
        elif msg.seq <= self._last_seq.get(msg.sender, -1):
            reason = "out_of_order"
        elif msg.role not in ALLOWED_ROLES[msg.kind]:
            reason = "role"
        if reason:
            self._reject(msg, reason)
            return None
        self._last_seq[msg.sender] = msg.seq
        return msg

    def _reject(self, msg: OperatorMessage, reason: str) -> None:
        self.counts[f"rejected_{reason}"] += 1
        self.rejections.add("operator", CodecError(reason, f"{msg.kind} seq {msg.seq} from {msg.sender} ({msg.role})"))
        self._event("rejected", msg.role, msg.sender, msg.seq, msg.stamp, f"{reason}: {msg.kind}")

    def wants_view(self, within_s: float = 1.0) -> int:
        """The camera size (px) an operator asked for within the last `within_s`, else 0: the
        actor renders for people only while one is attached and looking."""
        return self._view_px if self._view_px and self.clock() - self._view_stamp <= within_s else 0

    def _apply(self, msg: OperatorMessage) -> bool:
        if msg.view:
            self._view_px, self._view_stamp = msg.view, self.clock()
        k = msg.kind
        if k == "estop":
            if self.holder == "operator":
                self._release("revoked by E-stop")
            if not self.estop:
                self.estop = True
                self.counts["estops"] += 1
            self._event("estop", msg.role, msg.sender, msg.seq, msg.stamp, "latched")
            return True
        if k == "estop_clear":
            if not self.estop:
                self._reject(msg, "not_latched")
                return False
            self.estop = False
            self._event("estop_clear", msg.role, msg.sender, msg.seq, msg.stamp, "cleared")
            self._charge(msg.role, self.cfg.estop_clear_s, "estop_clear")
            return True
        if k == "label":
            self.counts[f"label_{msg.label}"] += 1
            self._event("label", msg.role, msg.sender, msg.seq, msg.stamp, msg.label)
            self._charge(msg.role, self.cfg.label_s, "label")
            return False
        if k == "takeover":
            if self.estop or self.holder == "operator":
                self._reject(msg, "estopped" if self.estop else "already_held")
                return False
            self._event("intervention_request", msg.role, msg.sender, msg.seq, msg.stamp)
            self.holder, self._sender, self._role = "operator", msg.sender, msg.role
            self._action, self._recovered, self._takeover_step, self._silent = None, False, self.step, 0
            self.counts["takeovers"] += 1
            self._event("controller_acceptance", "actor", self.id, -1, self.clock(), "operator holds authority")
            # The actor computes a policy proposal only inside the step, so at most the one
            # for this step is pending; it is dropped, never sent.
            self._event("policy_queue_purge", "actor", self.id, -1, self.clock(), "pending policy proposal dropped")
            return True
        if k in ("action", "handback") and (self.holder != "operator" or msg.sender != self._sender):
            self._reject(msg, "no_authority")
            return False
        if k == "action":
            self._action = np.asarray(msg.action, np.float32)
            self._action_stamp = msg.stamp
            return False
        if k == "handback":
            self._event("handback_request", msg.role, msg.sender, msg.seq, msg.stamp)
            self._release("handback")
            return True
        return False  # watch

    def _release(self, why: str) -> None:
        steps = self.step - self._takeover_step
        period = self.cell_time_s / self.step if self.step else 0.1
        self._charge(self._role, steps * period + self.cfg.takeover_overhead_s, "takeover")
        self.holder, self._action = "policy", None
        self._event("handback_approval", "actor", self.id, -1, self.clock(), f"{why}; policy acts from this step")

    def _event(self, kind: str, role: str, sender: str, seq: int, stamp: float, detail: str = "") -> None:
        self._records.append(AuthorityEvent(self.id, self.episode, self.step, kind, role, sender, seq, stamp,
                                            self.clock(), self.cell_time_s, detail))

    def _charge(self, role: str, seconds: float, reason: str) -> None:
        self._records.append(HumanCharge(self.id, self.episode, role, seconds, reason, self.cell_time_s))
