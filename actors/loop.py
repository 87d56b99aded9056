"""The actor's episode loop (DESIGN §5), one control step top to bottom:

observe → proposal (policy from the newest accepted checkpoint, swapped only here,
at the step boundary) → residual composition → Π_C → controller/physics (env.step)
→ reward terms + evaluator → MCAP record → publish transitions → halt check.
"""

from __future__ import annotations

import logging
import queue
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from hil.actors.compose import BaseSource, compose, policy_obs
from hil.actors.outbox import Outbox
from hil.actors.slot import PolicySlot
from hil.codec import CodecError
from hil.config import ActorConfig, LearnerConfig
from hil.keys import Keys
from hil.messages import Ack, Heartbeat, TransitionBatch
from hil.records import EpisodeRecord, EpisodeWriter, StepRecord
from hil.safety import SafetyLayer
from hil.transport import Transport

__all__ = ["ActorLoop", "ActorStats"]
log = logging.getLogger("hil.actor")


@dataclass
class ActorStats:
    steps: int = 0
    episodes: int = 0
    successes: int = 0
    mcap_steps: int = 0
    episode_success: list[tuple[int, bool]] = field(default_factory=list)  # (steps so far, success)


class ActorLoop:
    def __init__(self, actor_id: str, env: gym.Env, cfg: ActorConfig, safety: SafetyLayer, base: BaseSource,
                 slot: PolicySlot, out_dir: Path | None, transport: Transport | None = None, keys: Keys | None = None,
                 learner_cfg: LearnerConfig | None = None, deterministic: bool = False, seed: int = 0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.id, self.env, self.cfg, self.safety, self.base, self.slot = actor_id, env, cfg, safety, base, slot
        # The cell (or a generic env's adapter) answers safety_context() and protective_stop().
        self.cell = env if hasattr(env, "safety_context") else env.unwrapped
        self.out_dir = Path(out_dir) if out_dir else None
        self.transport, self.keys, self.lc = transport, keys, learner_cfg
        self.deterministic, self.clock = deterministic, clock
        self.rng = np.random.default_rng(seed)
        self.torch_gen = torch.Generator().manual_seed(seed)
        self.seed = seed
        self.residual = cfg.mode == "residual"
        self.stats = ActorStats()
        self.halted = False
        self.acks: queue.Queue = queue.Queue()
        self.halt_inbox: queue.Queue = queue.Queue()
        self.outbox: Outbox | None = None
        self._buffer: list[tuple] = []
        self._last_beat = 0.0
        self._control_period = 1.0 / getattr(getattr(self.cell, "cfg", None), "control_hz", 10.0)
        if transport is not None and keys is not None:
            self.outbox = Outbox(actor_id, lambda b: transport.publish(keys.transitions(actor_id), b),
                                 cfg.resend_after_s, clock)
            transport.subscribe(keys.acks, self.acks)
            transport.subscribe(keys.checkpoints, slot.inbox)
            transport.subscribe(keys.halt, self.halt_inbox)

    # -- the step -----------------------------------------------------------------------------
    def _policy_action(self, pobs: np.ndarray) -> np.ndarray:
        n = self.safety.act_dim
        if self.cfg.mode == "nominal":
            return np.zeros(n, np.float32)
        if self.slot.policy is None:
            if self.cfg.mode == "policy" and self.stats.steps < self.cfg.random_steps:
                return self.rng.uniform(-1, 1, n).astype(np.float32)
            return np.zeros(n, np.float32)  # residual zero: the base acts alone until a checkpoint
        return self.slot.policy.act(pobs, deterministic=self.deterministic, generator=self.torch_gen)

    def run_episode(self, episode: int, seed: int | None, max_steps: int | None = None) -> EpisodeRecord:
        obs, info = self.env.reset(seed=seed)
        self.base.reset()
        self.safety.reset()
        self.safety.clear_stop()  # a new episode starts after the (modelled) reset procedure
        writer = EpisodeWriter(self.out_dir / f"ep-{episode:06d}.mcap") if self.out_dir else None
        state = obs["state"]
        base = self.base(state)
        pobs = policy_obs(state, base, self.residual)
        versions, ret, t, record = {self.slot.version}, 0.0, 0, None
        while True:
            if self.slot.swap_if_newer():  # step boundary: the only place a policy changes
                versions.add(self.slot.version)
            self._service()
            policy_action = self._policy_action(pobs)
            proposal = compose(self.cfg.mode, base, policy_action, self.cfg.residual_alpha)
            stamp = self.clock()
            projection = self.safety.project(proposal, self.cell.safety_context(), stamp=stamp)
            if projection.flags.protective_stop:
                self.cell.protective_stop(self.safety.stop_reason)
            obs2, reward, terminated, truncated, info = self.env.step(projection.sent.astype(np.float32))
            t += 1
            record = info["record"]
            state2 = obs2["state"]
            base2 = self.base(state2)
            pobs2 = policy_obs(state2, base2, self.residual)
            quota_hit = max_steps is not None and self.stats.steps + 1 >= max_steps
            if writer:
                writer.write_step(StepRecord(
                    actor=self.id, episode=episode, step=t, cell_time_s=t * self._control_period,
                    obs=state.tolist(), next_obs=state2.tolist(), policy_action=policy_action.tolist(), base_action=base.action.tolist(),
                    proposal=proposal.tolist(), projected=projection.sent.tolist(), sent=projection.sent.tolist(),
                    projection_delta=projection.delta.tolist(), projection_flags=list(projection.flags.names()),
                    phase=base.phase, intervened=False, reward=float(reward),
                    reward_terms=asdict(record.reward_terms), success=bool(info["is_success"]),
                    terminated=bool(terminated), truncated=bool(truncated or quota_hit), verdict_reason=record.verdict.reason, force_n=record.force_n,
                    checkpoint_version=self.slot.version))
                self.stats.mcap_steps += 1
            self._buffer.append((pobs, policy_action, reward, pobs2, terminated, truncated or quota_hit,
                                 False, bool(info["is_success"]), episode, t))
            self.stats.steps += 1
            ret += float(reward)
            if len(self._buffer) >= self.cfg.batch_transitions or terminated or truncated or quota_hit:
                self._flush()
            self._wait_for_learner()
            state, base, pobs = state2, base2, pobs2
            if terminated or truncated or quota_hit or self._halt_requested():
                break
        self._flush()
        params = asdict(self.cell.params) if getattr(self.cell, "params", None) is not None else {}
        summary = EpisodeRecord(self.id, episode, seed, params.get("slice", ""), t, bool(info["is_success"]),
                                record.verdict.reason if record else "", ret, sorted(versions), params)
        if writer:
            writer.close(summary, t_ns=int(t * self._control_period * 1e9))
        self.stats.episodes += 1
        self.stats.successes += int(summary.success)
        self.stats.episode_success.append((self.stats.steps, summary.success))
        return summary

    # -- transport side --------------------------------------------------------------------------
    def _flush(self) -> None:
        if not self._buffer or self.outbox is None:
            self._buffer.clear()
            return
        rows = self._buffer
        self._buffer = []
        cols = list(zip(*rows))

        def payload(seq: int) -> bytes:
            return TransitionBatch(
                self.id, seq, self.slot.version,
                obs=np.stack(cols[0]).astype(np.float32), action=np.stack(cols[1]).astype(np.float32),
                reward=np.array(cols[2], np.float32), next_obs=np.stack(cols[3]).astype(np.float32),
                terminated=np.array(cols[4], np.uint8), truncated=np.array(cols[5], np.uint8),
                intervened=np.array(cols[6], np.uint8), success=np.array(cols[7], np.uint8),
                episode=np.array(cols[8], np.int64), step=np.array(cols[9], np.int64), sent_at=time.time()).to_bytes()

        self.outbox.send(payload, len(rows))

    def _service(self) -> None:
        """Read acks (forget persisted batches, re-send after a learner restart) and time out old ones."""
        if self.outbox is None:
            return
        while True:
            try:
                _, payload = self.acks.get_nowait()
            except queue.Empty:
                break
            try:
                self.outbox.on_ack(Ack.from_bytes(payload))
            except CodecError as exc:
                self.slot.rejections.add("acks", exc)
        self.outbox.tick()
        now = self.clock()
        if now - self._last_beat >= 0.5:
            self._last_beat = now
            self.transport.publish(self.keys.health(self.id), Heartbeat(self.id, "actor", self.counters()).to_bytes())

    def counters(self) -> dict:
        ob = self.outbox
        return {
            "steps": self.stats.steps, "episodes": self.stats.episodes, "successes": self.stats.successes,
            "mcap_steps": self.stats.mcap_steps, "checkpoint_version": self.slot.version,
            "swapped_versions": [v for v, _ in self.slot.swaps], "stale_checkpoints": self.slot.stale,
            "rejected": dict(self.slot.rejections.counts),
            "sent_transitions": ob.sent_transitions if ob else 0, "sent_batches": ob.seq if ob else 0,
            "resent_batches": ob.resent_batches if ob else 0, "unacked_transitions": ob.unacked if ob else 0,
            "projection_counts": dict(self.safety.counts),
        }

    def _halt_requested(self) -> bool:
        if not self.halt_inbox.empty():
            self.halted = True
        return self.halted

    def _wait_for_learner(self) -> None:
        """Flow control: pause while the actors are ahead of the learner's update-to-data ratio."""
        if self.outbox is None or self.lc is None or self.cfg.mode == "nominal":
            return
        while self.outbox.lead(self.lc.warmup_transitions, self.lc.utd) > self.cfg.max_lead_steps:
            if self._halt_requested():
                return
            time.sleep(0.005)
            self._service()

    def drain(self, timeout_s: float) -> bool:
        """After the last episode: wait until every batch is persisted by the learner."""
        if self.outbox is None:
            return True
        deadline = self.clock() + timeout_s
        while self.outbox.pending and self.clock() < deadline:
            self._service()
            time.sleep(0.02)
        return not self.outbox.pending
