"""The actor's episode loop (DESIGN §5), one control step top to bottom:

observe → proposal (policy from the newest accepted checkpoint, swapped only here,
at the step boundary) → residual composition → Π_C → controller/physics (env.step)
→ reward terms + evaluator → MCAP record → publish transitions → halt check.
"""

from __future__ import annotations

import logging
import queue
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from hil.actors.authority import AuthorityGate, residual_equivalent
from hil.actors.compose import BaseSource, compose, policy_obs
from hil.actors.outbox import Outbox
from hil.actors.slot import PolicySlot
from hil.codec import CodecError
from hil.config import ActorConfig, LearnerConfig, OperatorConfig
from hil.events import RewardEvent, encode_event
from hil.keys import Keys
from hil.messages import Ack, Heartbeat, TransitionBatch
from hil.messages import ActorState
from hil.records import EpisodeRecord, EpisodeWriter, StepRecord
from hil.safety import SafetyLayer
from hil.transport import Transport

__all__ = ["ActorLoop", "ActorStats", "EpisodeCounts"]
log = logging.getLogger("hil.actor")


@dataclass
class ActorStats:
    steps: int = 0
    episodes: int = 0
    successes: int = 0
    mcap_steps: int = 0
    estop_steps: int = 0
    quarantined_steps: int = 0
    episode_success: list[tuple[int, bool]] = field(default_factory=list)  # (steps so far, success)
    # (steps so far, takeovers, intervention steps, episode length) per episode
    interventions: list[tuple[int, int, int, int]] = field(default_factory=list)


@dataclass
class EpisodeCounts:
    takeovers: int = 0
    operator_steps: int = 0
    estop_steps: int = 0
    _last: str = "policy"

    def count(self, authority: str) -> None:
        if authority == "operator":
            self.operator_steps += 1
            self.takeovers += self._last != "operator"
        elif authority == "estop":
            self.estop_steps += 1
        self._last = authority


class ActorLoop:
    def __init__(self, actor_id: str, env: gym.Env, cfg: ActorConfig, safety: SafetyLayer, base: BaseSource,
                 slot: PolicySlot, out_dir: Path | None, transport: Transport | None = None, keys: Keys | None = None,
                 learner_cfg: LearnerConfig | None = None, deterministic: bool = False, seed: int = 0,
                 clock: Callable[[], float] = time.monotonic, gate: AuthorityGate | None = None,
                 operator_cfg: OperatorConfig | None = None, reward_model=None, reward_version: str = "",
                 success_weight: float = 0.0, resets=None, meter=None) -> None:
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
        self.gate, self.op_cfg = gate, operator_cfg or OperatorConfig()
        self.authority_log: list = []  # every AuthorityEvent / HumanCharge / RewardEvent of this actor
        # The classifier (hil.rewards.runtime.ClassifierReward) supplies the success part of the reward.
        self.reward_model, self.reward_version, self.success_weight = reward_model, reward_version, success_weight
        if gate is not None and (transport is None or keys is None):
            raise ValueError("an operator gate needs a transport (the operator talks over it)")
        self._buffer: list[tuple] = []
        self._frames: dict[str, np.ndarray] = {}
        self.resets = resets  # hil.actors.reset_side.ResetSide: the reset-owner FSM and fault injection
        self.meter = meter  # hil.actors.metering.MeterLink: the budget keeper meters every step
        self._last_beat = 0.0
        self._control_period = 1.0 / getattr(getattr(self.cell, "cfg", None), "control_hz", 10.0)
        self._horizon = int(getattr(getattr(self.cell, "cfg", None), "max_episode_steps", 0)) if cfg.episode_clock else 0
        if cfg.episode_clock and self._horizon <= 0:
            raise ValueError("actor.episode_clock needs the insertion cell (its max_episode_steps)")
        if transport is not None and keys is not None:
            self.outbox = Outbox(actor_id, lambda b: transport.publish(keys.transitions(actor_id), b),
                                 cfg.resend_after_s, clock)
            transport.subscribe(keys.acks, self.acks)
            transport.subscribe(keys.checkpoints, slot.inbox)
            transport.subscribe(keys.halt, self.halt_inbox)
            if gate is not None:
                transport.subscribe(keys.operator(actor_id), gate.inbox)

    # -- the step -----------------------------------------------------------------------------
    def _clock_at(self, t: int) -> float | None:
        """The episode clock the policy sees at step t (None when actor.episode_clock is off)."""
        return t / self._horizon if self._horizon else None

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
        if self.gate is not None and self.gate.estop and not self._wait_estop_clear(episode):
            self.halted = True
        if self.resets is not None and self.resets.next_obs is not None:
            obs, info = self.resets.next_obs, {}  # the reset procedure already reset the cell
            self.resets.next_obs = None
        else:
            obs, info = self.env.reset(seed=seed)
        if self.resets is not None:
            self.resets.begin(episode)
        self.base.reset()
        self.safety.reset()
        self.safety.clear_stop()  # a new episode starts after the (modelled) reset procedure
        writer = EpisodeWriter(self.out_dir / f"ep-{episode:06d}.mcap") if self.out_dir else None
        state = obs["state"]
        self._frames = {k: v for k, v in obs.items() if k != "state"}
        base = self.base(state)
        pobs = policy_obs(state, base, self.residual, self._clock_at(0))
        versions, ret, t, record = {self.slot.version}, 0.0, 0, None
        ep = EpisodeCounts()
        next_tick = self.clock()
        while not self.halted:
            if self.meter is not None and not self.meter.wait_turn(self._halt_requested):
                break  # halted by the keeper: the previous step was the last
            if self.slot.swap_if_newer():  # step boundary: the only place a policy changes
                versions.add(self.slot.version)
            self._service()
            authority, operator_action = self._listen(episode, t, state, base, next_tick, writer)
            next_tick = max(self.clock(), next_tick + self._control_period)
            if authority == "estop":
                self.cell.protective_stop("E-stop (operator)")
                policy_action = np.zeros(self.safety.act_dim, np.float32)
                proposal = np.zeros(4, np.float32)
            elif authority == "operator":
                proposal = operator_action
                policy_action = (residual_equivalent(operator_action, base.action, self._alpha(base))
                                 if self.residual else operator_action.copy())
            else:
                policy_action = self._policy_action(pobs)
                proposal = compose(self.cfg.mode, base, policy_action, self.cfg.residual_alpha)
            if self.resets is not None:  # the reset FSM enforces who may command the cell
                self.resets.authorize(authority, authority == "operator", authority == "estop",
                                      t * self._control_period)
                self.resets.before_step(t)
            stamp = self.clock()
            projection = self.safety.project(proposal, self.cell.safety_context(), stamp=stamp)
            if projection.flags.protective_stop:
                self.cell.protective_stop(self.safety.stop_reason)
            obs2, reward, terminated, truncated, info = self.env.step(projection.sent.astype(np.float32))
            t += 1
            fault = False
            if self.resets is not None:
                obs2, fault = self.resets.after_step(t, obs2)
                truncated = truncated or (fault and not terminated)
            intervened = authority == "operator"
            ep.count(authority)
            record = info["record"]
            self._frames = {k: v for k, v in obs2.items() if k != "state"}
            prob = -1.0
            if self.reward_model is not None:
                prob = self.reward_model.probability(self._frames)
                decided = self.reward_model.observe(episode, t, prob, bool(info["is_success"]), t * self._control_period)
                reward = float(reward) + self.success_weight * (float(decided) - record.reward_terms.success)
            state2 = obs2["state"]
            base2 = self.base(state2)
            pobs2 = policy_obs(state2, base2, self.residual, self._clock_at(t))
            quota_hit = max_steps is not None and self.stats.steps + 1 >= max_steps
            if writer:
                writer.write_step(StepRecord(
                    actor=self.id, episode=episode, step=t, cell_time_s=t * self._control_period,
                    obs=state.tolist(), next_obs=state2.tolist(), policy_action=policy_action.tolist(), base_action=base.action.tolist(),
                    proposal=proposal.tolist(), projected=projection.sent.tolist(), sent=projection.sent.tolist(),
                    projection_delta=projection.delta.tolist(), projection_flags=list(projection.flags.names()),
                    phase=base.phase, intervened=intervened, authority=authority, reward=float(reward),
                    reward_terms=asdict(record.reward_terms), success=bool(info["is_success"]),
                    terminated=bool(terminated), truncated=bool(truncated or quota_hit), verdict_reason=record.verdict.reason, force_n=record.force_n,
                    checkpoint_version=self.slot.version, classifier_prob=prob, reward_version=self.reward_version))
                self.stats.mcap_steps += 1
                every = self.cfg.record_frames_every
                if every and t % every == 0:
                    for cam, image in self._frames.items():
                        writer.write_frame(cam, image, int(t * self._control_period * 1e9))
            if self.meter is not None:
                self.meter.charge(episode, t, record.force_n, projection.flags.rejected_stale)
            if authority != "estop":  # E-stop steps are nobody's action: kept out of replay
                self._buffer.append((pobs, policy_action, reward, pobs2, terminated, truncated or quota_hit,
                                     intervened, bool(info["is_success"]), episode, t))
                self.stats.steps += 1
            else:
                self.stats.estop_steps += 1
            ret += float(reward)
            if self.resets is None and (len(self._buffer) >= self.cfg.batch_transitions or terminated or truncated
                                        or quota_hit):
                self._flush()  # with resets, an episode's transitions wait for its reset verdict
            self._wait_for_learner()
            state, base, pobs = state2, base2, pobs2
            if terminated or truncated or quota_hit or self._halt_requested():
                break
        reward_events = []
        if self.reward_model is not None and record is not None:
            self.reward_model.end_episode(episode, t, prob, bool(info["is_success"]), t * self._control_period)
            reward_events = list(self.reward_model.events)
        if self.gate is not None:
            self.gate.at(episode, t, t * self._control_period)
            self.gate.end_episode()
        self._record_authority(writer)
        quarantined, reset_state = False, ""
        if self.gate is not None and self.gate.estop and not self.halted and not self._wait_estop_clear(episode + 1):
            self.halted = True  # never cleared: the cell stays held, no reset runs under a latched E-stop
        if self.resets is not None and record is not None and not self.halted:  # a halt: safe hold, no reset
            quarantined = self.resets.end_episode(episode, t, reward_events, writer)
            reset_state = self.resets.records[-1].state
            if quarantined:  # kept out of replay: never sent to the learner
                self.stats.quarantined_steps += len(self._buffer)
                self._buffer.clear()
        self._flush()
        params = asdict(self.cell.params) if getattr(self.cell, "params", None) is not None else {}
        success = bool(info.get("is_success", False))  # {} when a halt came before the first step
        summary = EpisodeRecord(self.id, episode, seed, params.get("slice", ""), t, success,
                                record.verdict.reason if record else "", ret, sorted(versions), params,
                                ep.takeovers, ep.operator_steps, ep.estop_steps, self.reward_version,
                                reset_state, quarantined)
        if writer:
            writer.close(summary, t_ns=int(t * self._control_period * 1e9))
        self.stats.episodes += 1
        self.stats.successes += int(summary.success)
        self.stats.episode_success.append((self.stats.steps, success))
        self.stats.interventions.append((self.stats.steps, ep.takeovers, ep.operator_steps, t))
        return summary

    # -- operator side ---------------------------------------------------------------------------
    def _alpha(self, base) -> float:
        alpha = self.cfg.residual_alpha
        return float(alpha[base.phase_index] if 0 <= base.phase_index < len(alpha) else alpha[-1])

    def _listen(self, episode: int, t: int, state: np.ndarray, base, next_tick: float, writer) -> tuple[str, np.ndarray | None]:
        """Show the operator this state, take its messages at the step boundary, say who acts."""
        gate = self.gate
        if gate is None:
            return "policy", None
        gate.at(episode, t, t * self._control_period)
        self._publish_state(episode, t, state, base.phase)
        if self.op_cfg.lockstep:
            gate.wait_reply(t, self.op_cfg.reply_timeout_s, lambda: self._publish_state(episode, t, state, base.phase))
        else:
            # Realtime: wait for the tick, but a takeover or E-stop preempts the wait, so the
            # operator's first command goes out without waiting out the policy's period.
            while self.clock() < next_tick:
                if gate.poll(block_s=max(0.0, min(0.01, next_tick - self.clock()))):
                    if gate.holder == "operator":
                        gate.poll(block_s=0.01)  # the operator's first command follows its takeover
                    break
        gate.poll()
        authority, action = gate.command()
        self._record_authority(writer)
        return authority, action

    def _publish_state(self, episode: int, t: int, state: np.ndarray, phase: str) -> None:
        gate = self.gate
        true_state = self.cell.true_state() if hasattr(self.cell, "true_state") else state
        authority = "estop" if gate.estop else gate.holder
        force = float(np.linalg.norm(state[12:15])) if state.shape[0] >= 15 else 0.0
        msg = ActorState(self.id, episode, t, phase, authority, gate.estop, force, time.time(), state, true_state,
                         self._frames if t >= 0 else {})
        self.transport.publish(self.keys.state(self.id), msg.to_bytes())

    def _record_authority(self, writer) -> None:
        """Authority events, human charges and reward events to MCAP and `events/<actor>`."""
        records = self.gate.drain_records() if self.gate is not None else []
        if self.reward_model is not None:
            records += self.reward_model.drain_events()
        for rec in records:
            self.authority_log.append(rec)
            if writer:
                writer.write_event(rec, int(rec.cell_time_s * 1e9))
            if self.transport is not None:
                self.transport.publish(self.keys.events(self.id), encode_event(rec))

    def _wait_estop_clear(self, episode: int) -> bool:
        """Between episodes under a latched E-stop: keep showing the state until the safety
        operator clears it (True) or the wait runs out (False: the actor halts)."""
        deadline = self.clock() + self.op_cfg.estop_wait_s
        state = np.zeros(25, np.float32)  # no episode running: nothing to show but the E-stop
        while self.gate.estop and self.clock() < deadline and not self._halt_requested():
            self.gate.at(episode, 0, 0.0)
            self._publish_state(episode, -1, state, "estop")
            self.gate.poll(block_s=0.05)
            self._service()
        self._record_authority(None)
        return not self.gate.estop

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
                episode=np.array(cols[8], np.int64), step=np.array(cols[9], np.int64), sent_at=time.time(),
                reward_version=self.reward_version).to_bytes()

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
            "projection_counts": dict(self.safety.counts), "estop_steps": self.stats.estop_steps,
            "quarantined_steps": self.stats.quarantined_steps,
            "operator": dict(self.gate.counts) if self.gate else {},
            "operator_rejected": dict(self.gate.rejections.counts) if self.gate else {},
            "reward_version": self.reward_version,
            "reward_events": self._reward_event_counts(),
            "metered_ticks": self.meter.tick if self.meter else 0,
            "keeper_wait_s": self.meter.waited_s if self.meter else 0.0,
            "keeper_resent": self.meter.resent if self.meter else 0,
            "classifier_disagreement": self.reward_model.monitor.disagreements if self.reward_model else 0,
            "classifier_steps": self.reward_model.monitor.total if self.reward_model else 0,
        }

    def _reward_event_counts(self) -> dict[str, int]:
        return dict(Counter(rec.kind for rec in self.authority_log if isinstance(rec, RewardEvent)))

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
