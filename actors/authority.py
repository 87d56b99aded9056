"""The actor's authority gate: who commands the cell at this control step.

Operator messages are validated in arrival order (well formed, not stale, in order per
sender, sent by a role allowed to send that kind); the valid ones are applied with
E-stop first. Every change is an `AuthorityEvent` on the actor's timeline:

    intervention_request → controller_acceptance → policy_queue_purge → human_recovery
    → handback_request → handback_approval

E-stop latches and revokes operator authority; only the safety-operator role clears
it. Human time is charged by role in cell time (`HumanCharge`).

While an operator holds authority, a step without a fresh command is a "hold" (zero motion,
kept out of replay and out of the intervention quota): a person who holds still (its window sends
`hold`), holds the cell; only an operator that sends nothing at all for
`silent_hold_steps` steps loses the takeover. A person's takeover (teleop, stub) lasts until
they hand back, across an episode's end (`takeover_continues`); a scripted supervisor's ends
with its episode. `notices()` says, in words, what was refused or ended lately, for the
window.
"""

from __future__ import annotations

import logging
import time
from collections import Counter, deque
from collections.abc import Callable

import numpy as np

from hil.codec import CodecError, Rejections
from hil.inbox import Inbox
from hil.config import OperatorConfig
from hil.events import AuthorityEvent, HumanCharge
from hil.messages import ALLOWED_ROLES, OperatorMessage

__all__ = ["AuthorityGate"]
log = logging.getLogger("hil.actor")

# Why the actor refused an operator message, in a person's words (the window shows them).
_REFUSALS = {"stale": "it arrived too late (older than operator.deadline_s)",
             "future_stamp": "its clock is ahead of the actor's", "out_of_order": "it came out of order",
             "role": "this role may not send it", "not_latched": "no E-stop is latched",
             "estopped": "the E-stop is latched (the safety operator clears it first)",
             "already_held": "an operator already holds this actor",
             "no_authority": "you hold no takeover on this actor (T takes over)"}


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
        self._silent = 0  # steps in a row the holding operator sent nothing at all
        self._holder_seen = 0.0  # stamp of the holding operator's newest message (any kind)
        self._takeover_step = 0
        self._carried_steps = 0  # steps of this takeover in episodes already ended
        self._notices: deque[str] = deque(maxlen=4)  # refusals and ends in words, newest last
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
            now = self.clock()
            if self._action is None or now - self._action_stamp > self.cfg.deadline_s:
                self.counts["operator_hold_steps"] += 1
                self._silent = 0 if now - self._holder_seen <= self.cfg.deadline_s else self._silent + 1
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
        """The episode ended under operator authority. A person keeps it into the next episode
        (`takeover_continues`, charged when they hand back); a script's takeover ends here."""
        if self.holder != "operator":
            return
        if self.cfg.person_at_window:
            self._carried_steps += self.step - self._takeover_step
            self._takeover_step = 0
            self.counts["takeovers_across_episodes"] += 1
            self._event("takeover_continues", "actor", self.id, -1, self.clock(),
                        f"episode {self.episode} ended; {self._sender} still holds authority (H hands back)")
            self._notice(f"episode {self.episode} ended: you still hold the cell (H hands back)")
        else:
            self._release("episode end")

    def notices(self) -> tuple[str, ...]:
        """The latest refusals and ends in words ("step 41: H refused: ..."), newest last."""
        return tuple(self._notices)

    def _notice(self, text: str) -> None:
        self._notices.append(f"ep {self.episode} step {self.step}: {text}")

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
        if msg.kind != "hold":  # a window's holds go on for a tick or two after a takeover ends: no notice each
            self._notice(f"{msg.kind} refused: {_REFUSALS.get(reason, reason)}")
        self.rejections.add("operator", CodecError(reason, f"{msg.kind} seq {msg.seq} from {msg.sender} ({msg.role})"))
        self._event("rejected", msg.role, msg.sender, msg.seq, msg.stamp, f"{reason}: {msg.kind}")

    def wants_view(self, within_s: float = 1.0) -> int:
        """The camera size (px) an operator asked for within the last `within_s`, else 0: the
        actor renders for people only while one is attached and looking."""
        return self._view_px if self._view_px and self.clock() - self._view_stamp <= within_s else 0

    def _apply(self, msg: OperatorMessage) -> bool:
        # Only the holder's own actions and holds keep its takeover alive: a restarted operator
        # under the same name, which does not know it held authority, only watches, and the
        # takeover ends as silent.
        if self.holder == "operator" and msg.sender == self._sender and msg.kind in ("action", "hold"):
            self._holder_seen = max(self._holder_seen, msg.stamp)
            if msg.kind == "hold":  # the holder commands no motion now: hold still, not its last action
                self._action = None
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
            self._holder_seen, self._carried_steps = msg.stamp, 0
            self.counts["takeovers"] += 1
            self._event("controller_acceptance", "actor", self.id, -1, self.clock(), "operator holds authority")
            # The actor computes a policy proposal only inside the step, so at most the one
            # for this step is pending; it is dropped, never sent.
            self._event("policy_queue_purge", "actor", self.id, -1, self.clock(), "pending policy proposal dropped")
            return True
        if k in ("action", "hold", "handback") and (self.holder != "operator" or msg.sender != self._sender):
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
        return False  # watch, or hold (applied above)

    def _release(self, why: str) -> None:
        steps = self._carried_steps + self.step - self._takeover_step
        self._carried_steps = 0
        if why != "handback":
            self._notice(f"takeover ended: {why}")
        period = self.cell_time_s / self.step if self.step else 0.1
        self._charge(self._role, steps * period + self.cfg.takeover_overhead_s, "takeover")
        self.holder, self._action = "policy", None
        self._event("handback_approval", "actor", self.id, -1, self.clock(), f"{why}; policy acts from this step")

    def _event(self, kind: str, role: str, sender: str, seq: int, stamp: float, detail: str = "") -> None:
        self._records.append(AuthorityEvent(self.id, self.episode, self.step, kind, role, sender, seq, stamp,
                                            self.clock(), self.cell_time_s, detail))

    def _charge(self, role: str, seconds: float, reason: str) -> None:
        self._records.append(HumanCharge(self.id, self.episode, role, seconds, reason, self.cell_time_s))
