"""The actor's side of the learner link: transitions out (at-least-once, `Outbox`), acks
in, heartbeats to the launcher, and flow control.

Flow control: the actor pauses while it is more than `actor.max_lead_steps` transitions
ahead of what the learner's updates cover; the learner says in each ack how many
transitions its updates cover, so the actor never re-derives the learner's schedule.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from hil.actors.hooks import ActorHook, EpisodeEnd, StepDone, StepStart
from hil.actors.outbox import Outbox
from hil.codec import Rejections
from hil.inbox import Inbox
from hil.keys import Keys
from hil.messages import Ack, Heartbeat, TransitionBatch

__all__ = ["LearnerLink", "EpisodeRelease"]


class LearnerLink(ActorHook):
    """Buffers every non-E-stop step, sends batches, reads acks, waits for the learner."""

    RANK = {"before": 10, "after": 60, "end": 80}  # sends only what is recorded

    def __init__(self, actor_id: str, transport, keys: Keys, batch_transitions: int, resend_after_s: float,
                 max_lead_steps: float, rejections: Rejections, counters: Callable[[], dict],
                 hold_episodes: bool = False, flow_control: bool = True, reward_version: str = "",
                 halted: Callable[[], bool] = lambda: False, clock: Callable[[], float] = time.monotonic,
                 spool: Path | None = None, encoder: str = "") -> None:
        self.encoder = encoder  # the image encoder's sha256 (hil.vision): every batch names it
        self.id, self.transport, self.keys, self.clock = actor_id, transport, keys, clock
        self.batch_transitions, self.max_lead_steps, self.flow_control = batch_transitions, max_lead_steps, flow_control
        self.hold_episodes = hold_episodes  # with resets, an episode's transitions wait for its reset verdict
        self.halted, self.status = halted, counters
        self.outbox = Outbox(actor_id, lambda b: transport.publish(keys.transitions(actor_id), b), resend_after_s,
                             clock, spool=spool)
        self.acks: Inbox[Ack] = Inbox(Ack.from_bytes, rejections).subscribe(transport, keys.acks)
        self.buffer: list[tuple] = []
        self.version = 0
        self.reward_version = reward_version  # every batch carries it; the learner refuses any other
        self.quarantined_steps = 0
        self.after_end_steps = 0  # a sparse block's steps after the classifier ended the learner's episode
        self.flow_wait_s = 0.0  # summed time the cell held still waiting for the learner (s)
        self._unclaimed_wait = 0.0  # of it, what the next step's action age must not count (s)
        self._last_beat = 0.0

    # -- as an actor hook -----------------------------------------------------------------------
    def before(self, step: StepStart) -> StepStart:
        self.service()
        # The flow-control wait after the last step held the simulated cell still: it is no part
        # of the next action's age (as the keeper's lease waits are not).
        paused, self._unclaimed_wait = self._unclaimed_wait, 0.0
        return replace(step, paused_s=step.paused_s + paused) if paused else step

    def after(self, step: StepDone) -> StepDone:
        self.version = step.checkpoint_version
        # Nobody's action (E-stop, hold) and the steps after a sparse block's classifier ended the
        # learner's episode are kept out of replay.
        terminal = step.terminated or step.learner_terminal
        if step.authority in ("estop", "hold"):
            pass  # counted as the loop's E-stop and hold steps
        elif step.after_learner_end:
            self.after_end_steps += 1
        else:
            self.buffer.append((step.pobs, step.policy_action, step.reward, step.next_pobs, terminal,
                                step.truncated or step.quota_hit, step.authority == "operator", step.success,
                                step.episode, step.t))
        if not self.hold_episodes and (len(self.buffer) >= self.batch_transitions or terminal
                                       or step.truncated or step.quota_hit):
            self.flush()
        self.wait_for_learner()
        return step

    def end(self, end: EpisodeEnd) -> EpisodeEnd:
        if end.quarantined:  # kept out of replay: never sent to the learner
            self.quarantined_steps += len(self.buffer)
            self.buffer.clear()
        self.flush(hold=True)  # published by EpisodeRelease once the episode's record is closed
        return end

    # -- the link -------------------------------------------------------------------------------
    def flush(self, hold: bool = False) -> None:
        if not self.buffer:
            return
        rows, self.buffer = self.buffer, []
        cols = list(zip(*rows))

        def payload(seq: int) -> bytes:
            return TransitionBatch(
                self.id, seq, self.version,
                obs=np.stack(cols[0]).astype(np.float32), action=np.stack(cols[1]).astype(np.float32),
                reward=np.array(cols[2], np.float32), next_obs=np.stack(cols[3]).astype(np.float32),
                terminated=np.array(cols[4], np.uint8), truncated=np.array(cols[5], np.uint8),
                intervened=np.array(cols[6], np.uint8), success=np.array(cols[7], np.uint8),
                episode=np.array(cols[8], np.int64), step=np.array(cols[9], np.int64), sent_at=time.time(),
                reward_version=self.reward_version, encoder=self.encoder).to_bytes()

        if hold:
            self.outbox.hold(payload, len(rows), int(cols[8][-1]))
        else:
            self.outbox.send(payload, len(rows))

    def service(self) -> None:
        """Read acks (forget persisted batches, re-send after a learner restart), time out old
        ones, and send a heartbeat every 0.5 s."""
        for ack in self.acks.drain():
            self.outbox.on_ack(ack)
        self.outbox.tick()
        now = self.clock()
        if now - self._last_beat >= 0.5:
            self.beat()

    def beat(self, counters: dict | None = None) -> None:
        self._last_beat = self.clock()
        self.transport.publish(self.keys.health(self.id),
                               Heartbeat(self.id, "actor", counters or self.status()).to_bytes())

    def wait_for_learner(self) -> None:
        """Flow control: pause while this actor is ahead of what the learner's updates cover."""
        if not self.flow_control:
            return
        start = time.monotonic()
        while self.outbox.lead() > self.max_lead_steps:
            if self.halted():
                break
            time.sleep(0.005)
            self.service()
        waited = time.monotonic() - start
        self.flow_wait_s += waited
        self._unclaimed_wait += waited

    def drain(self, timeout_s: float) -> bool:
        """After the last episode: wait until every batch is persisted by the learner."""
        self.outbox.release()  # (every episode's record is closed by now)
        deadline = self.clock() + timeout_s
        while self.outbox.pending and self.clock() < deadline:
            self.service()
            time.sleep(0.02)
        return not self.outbox.pending

    def counters(self) -> dict:
        ob = self.outbox
        return {"sent_transitions": ob.sent_transitions, "sent_batches": ob.seq, "resent_batches": ob.resent_batches,
                "unacked_transitions": ob.unacked, "quarantined_steps": self.quarantined_steps,
                "after_learner_end_steps": self.after_end_steps,
                "restored_batches": ob.restored, "flow_wait_s": round(self.flow_wait_s, 3)}


class EpisodeRelease(ActorHook):
    """Publishes the episode's held batch once the recorder has closed its record (`Outbox.hold`)."""

    RANK = {"end": 92}  # after the recorder (90), before the status snapshot (95)

    def __init__(self, link: LearnerLink) -> None:
        self.link = link

    def end(self, end: EpisodeEnd) -> EpisodeEnd:
        self.link.outbox.release()
        return end
