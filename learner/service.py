"""The learner process: ingest transitions, update RLPD, stream and persist checkpoints.

Loop (one pass per iteration, top to bottom):
  drain inbox → validate, de-duplicate, add to replay
  update      → RLPD updates owed by the update-to-data ratio
  checkpoint  → every K updates or T seconds: publish weights, persist replay + state, ack
  heartbeat   → counters for the launcher; ack → what is persisted, for the actors
On restart it resumes from the newest state file and its replay segments; actors
re-send whatever was not yet persisted, and de-duplication drops what was.
"""

from __future__ import annotations

import json
import logging
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import numpy as np
import safetensors.numpy as stnp
import torch

from hil.camera_heads import CameraLayout
from hil.codec import CodecError, Rejections, safetensors_metadata
from hil.config import HilConfig, config_hash, to_dict
from hil.inbox import Inbox
from hil.keys import Keys
from hil.messages import Ack, CheckpointMessage, Heartbeat, TrainingFreeze, TransitionBatch
from hil.policy import atomic_write_bytes, save_policy
from hil.transport import Transport
from hil.learner.replay import ReplayStore
from hil.learner.rlpd import RLPDAgent

__all__ = ["LearnerService"]
log = logging.getLogger("hil.learner")


# A learner with no updates owed persists what arrived once no batch came for this long (s).
QUIET_PERSIST_S = 0.5


def camera_layout_of(cfg: HilConfig, vision: tuple[int, int, int, str] | None) -> CameraLayout | None:
    """The learned per-camera heads' layout for a vision block (`vision.camera_head` > 0)."""
    if vision is None or cfg.vision.camera_head <= 0:
        return None
    head, view = vision[0], vision[1]
    cameras = len(cfg.cell.cameras.names)
    return CameraLayout(head, cameras, view // cameras, cfg.vision.camera_head)


class LearnerService:
    def __init__(self, cfg: HilConfig, out: Path, transport: Transport, obs_dim: int, act_dim: int,
                 demos: dict[str, np.ndarray] | None = None, clock: Callable[[], float] = time.monotonic,
                 vision: tuple[int, int, int, str] | None = None) -> None:
        """`obs_dim` is what the policy sees; with `vision` = (head, view, V, encoder sha256) the
        transitions carry V image-feature views (hil.vision) and the replay picks one per row."""
        self.cfg, self.lc = cfg, cfg.learner
        self.out = Path(out)
        self.ckpt_dir = self.out / "checkpoints"
        self.replay_dir = self.out / "replay"
        self.transport, self.clock = transport, clock
        self.keys = Keys(cfg.transport.block)
        self.obs_dim, self.act_dim = obs_dim, act_dim
        torch.set_num_threads(self.lc.torch_threads)
        self.agent = RLPDAgent(obs_dim, act_dim, self.lc, seed=self.lc.seed, camera_layout=camera_layout_of(cfg, vision))
        views, wire_dim, self.encoder_sha256 = None, obs_dim, ""
        if vision is not None:
            head, view, n_views, encoder_sha256 = vision
            views, wire_dim = (head, view, n_views), head + view * n_views
            self.encoder_sha256 = encoder_sha256
            for net in (self.agent.actor, self.agent.policy_ema):
                if net is not None:
                    net.encoder_sha256 = encoder_sha256  # every checkpoint names the encoder it reads
        self.replay = ReplayStore(wire_dim, act_dim, self.lc.replay_capacity, self.lc.interventions_to_demo,
                                  self.lc.intervention_penalty, views)
        self.rng = np.random.default_rng(self.lc.seed)
        self.rejections = Rejections("learner")
        self.incarnation = uuid.uuid4().hex[:8]
        self.version = 0
        self.segments = 0
        self.persisted: dict[str, int] = {}
        self.normalized = False
        self.resumed_from: int | None = None  # policy version of the state resumed from
        self.resumed_transitions = 0
        self.orphaned = 0
        self.update_s = 0.0
        self.resumed_updates = 0
        self._last_arrival_t = clock()  # when a batch last arrived (s, this clock)
        from hil.rewards.runtime import reward_version

        self.reward_version = reward_version(cfg)
        self.freezes_in = Inbox(TrainingFreeze.from_bytes, self.rejections).subscribe(transport, self.keys.freeze)
        self.frozen_by: set[str] = set()
        self.freezes, self.frozen_steps, self.frozen_s, self._frozen_since = 0, 0, 0.0, 0.0
        self._freeze_seqs: dict[str, int] = {}  # newest freeze seq seen per actor
        self.halted_by = ""
        if demos is not None:
            self.replay.add_demos(demos)
        self._resume()
        self.inbox = Inbox(lambda p: TransitionBatch.from_bytes(p, wire_dim, act_dim, cfg.transport.max_message_bytes),
                           self.rejections).subscribe(transport, self.keys.all_transitions)
        self._last_ckpt_t = clock()
        self._last_ckpt_updates = self.agent.critic_updates
        self._last_beat = 0.0
        self.last_metrics: dict = {}  # the last update's losses (metrics.jsonl, the live view)
        self._started = time.monotonic()  # wall-clock origin of metrics.jsonl's since_start_s
        self.view = None  # hil.viewlog.ViewLog when the block streams a live view (viz.live)
        if cfg.viz.live:
            from hil.viewlog import ViewLog

            self.view = ViewLog.live(cfg.viz.live, cfg.transport.block, "learner")
        self.stopping = False
        # Compile the losses while the actors start (their first 200 transitions took ~15 s of a
        # block, the compilation 20-45 s more): meanwhile the loop drains, acks and beats.
        self._warming = None
        self.compile_s = 0.0
        if self.agent.compiles:
            self._warming = threading.Thread(target=self._warm_up, name="hil-compile", daemon=True)
            self._warming.start()

    def _warm_up(self) -> None:
        """The compilation, timed, on the learner's own core (widened to every core it measured no
        sooner in the main job: the first update 42.7 against 37.8 s into training)."""
        t0 = time.monotonic()
        self.agent.warm_up()
        self.compile_s = time.monotonic() - t0

    @property
    def warming(self) -> bool:
        """Whether the losses are still being compiled (no update may run meanwhile)."""
        if self._warming is not None and not self._warming.is_alive():
            self._warming = None
        return self._warming is not None

    # -- resume ------------------------------------------------------------------------------
    def _resume(self) -> None:
        states = sorted(self.ckpt_dir.glob("state-*.safetensors"))
        if not states:  # a first start, or a predecessor killed before its first state: nothing it
            self._set_aside_orphans()  # wrote was published (publishing comes after the state)
            return
        data = states[-1].read_bytes()
        tensors = stnp.load(data)
        meta = safetensors_metadata(data)
        info = json.loads(meta["learner"])
        self.agent.load_state_tensors(tensors, json.loads(meta["agent"]))
        self.version = int(info["version"])
        self.segments = int(info["segments"])
        self.persisted = {k: int(v) for k, v in info["persisted"].items()}
        self.normalized = bool(info["normalized"])
        for i in range(1, self.segments + 1):
            self.replay.load_segment(self.replay_dir / f"seg-{i:06d}.safetensors")
        self._set_aside_orphans()
        self.resumed_from = self.version
        self.resumed_updates = self.agent.critic_updates
        self.resumed_transitions = self.replay.received
        log.info("learner resumed from version %d with %d transitions", self.version, self.replay.received)

    def _set_aside_orphans(self) -> None:
        """Files a killed predecessor wrote after its last state (a checkpoint cut short): never
        published (publishing comes last) and not in the state, so their numbers will be written
        again. They move to orphaned/<this incarnation>/ instead of being overwritten."""
        policies = [p for p in self.ckpt_dir.glob("policy-*.safetensors") if int(p.stem.split("-")[1]) > self.version]
        segments = [p for p in self.replay_dir.glob("seg-*.safetensors") if int(p.stem.split("-")[1]) > self.segments]
        for p in policies + segments:
            dest = self.out / "orphaned" / self.incarnation / p.parent.name / p.name
            dest.parent.mkdir(parents=True, exist_ok=True)
            p.rename(dest)
            log.info("set aside %s (written after the last state: a checkpoint cut short)", p.name)
        self.orphaned = len(policies) + len(segments)

    # -- one iteration -----------------------------------------------------------------------
    def drain(self, max_items: int = 200) -> int:
        got = 0
        for key, batch in self.inbox.drain_keyed(max_items=max_items):
            if batch.reward_version != self.reward_version:  # a block never mixes reward versions
                self.rejections.add(key, CodecError("reward_version", f"batch from {batch.actor} has reward "
                                                    f"{batch.reward_version!r}, this block {self.reward_version!r}"))
                continue
            if batch.encoder != self.encoder_sha256:  # features of another encoder mean other inputs
                self.rejections.add(key, CodecError("encoder", f"batch from {batch.actor} has features of encoder "
                                                    f"{batch.encoder[:12] or 'none'}, this block's is "
                                                    f"{self.encoder_sha256[:12] or 'none'}"))
                continue
            got += self.replay.ingest(batch)
        if got:
            self._last_arrival_t = self.clock()
        return got

    def updates_owed(self) -> int:
        online = self.replay.received - self.lc.warmup_transitions
        if online <= 0:
            return 0
        return online * self.lc.utd - self.agent.critic_updates

    def _normalize_once(self) -> None:
        """Fix the observation normalization from the data at hand when updates begin."""
        src = self.replay.demo if len(self.replay.demo) else self.replay.online
        obs = src.data["obs"][: len(src), : self.obs_dim]  # with image features: view 0, the actors' own
        self.agent.set_normalization(obs.mean(0), obs.std(0) + 1e-3)
        self.normalized = True

    def _read_freezes(self) -> None:
        for msg in self.freezes_in.drain():
            last = self._freeze_seqs.get(msg.actor, 0)
            if msg.seq < last:  # an older message overtaken by a newer one: its state is stale
                continue
            self._freeze_seqs[msg.actor] = msg.seq
            was = bool(self.frozen_by)
            if msg.frozen:
                self.frozen_by.add(msg.actor)
                self.freezes += msg.seq > last  # re-sends repeat the seq: one freeze, counted once
            else:
                self.frozen_by.discard(msg.actor)
            if was != bool(self.frozen_by):
                now = self.clock()
                if was:
                    self.frozen_s += now - self._frozen_since
                self._frozen_since = now
                log.info("training %s (%s: %s)", "frozen" if self.frozen_by else "resumed", msg.actor, msg.reason)

    @property
    def frozen(self) -> bool:
        return bool(self.frozen_by)

    def halt(self, reason: str) -> None:
        """The keeper halted the block: no more updates; the policy so far is checkpointed."""
        if self.halted_by:
            return
        self.halted_by = reason
        log.info("halted (%s): updates stop, final checkpoint", reason)
        self.checkpoint()

    def step(self, max_updates: int = 8) -> dict:
        self.drain()
        self._read_freezes()
        metrics: dict = {}
        if self.frozen_by or self.halted_by:  # reward ambiguity (until adjudicated) or a budget halt
            self.frozen_steps += 1
            if self.halted_by and self.replay.has_pending:
                self.persist()  # the actors' last transitions after a halt: durable and acked at once
            now = self.clock()
            if now - self._last_beat >= 0.25:
                self.beat()
            return metrics
        owed = 0 if self.warming else self.updates_owed()
        if owed > 0 and not self.normalized:
            self._normalize_once()
        for _ in range(min(max_updates, max(0, owed) // self.lc.utd)):
            t0 = time.perf_counter()
            metrics = self.agent.update(lambda: self.replay.sample(
                self.lc.batch_size, self.lc.demo_ratio, self.rng, self.lc.n_step, self.lc.gamma))
            self.update_s += time.perf_counter() - t0
            self.last_metrics = metrics
        now = self.clock()
        due_updates = self.agent.critic_updates - self._last_ckpt_updates >= self.lc.checkpoint_every_updates
        due_time = now - self._last_ckpt_t >= self.lc.checkpoint_every_s and self.agent.critic_updates > self._last_ckpt_updates
        if due_updates or due_time:
            self.checkpoint()
        elif now - self._last_ckpt_t >= self.lc.checkpoint_every_s and self.replay.has_pending:
            self.persist()  # no new policy, but what arrived is made durable (and acked) anyway
            self._last_ckpt_t = now
        elif self.replay.has_pending and owed <= 0 and now - self._last_arrival_t >= QUIET_PERSIST_S:
            # Caught up and nothing new for a moment: the actors have finished (or wait on an
            # ack). Persist now rather than at the next periodic checkpoint, up to 10 s away,
            # which every actor's final drain would otherwise wait out.
            self.persist()
        if now - self._last_beat >= 0.25:
            self.beat()
        return metrics

    # -- checkpoints, persistence, acks -------------------------------------------------------
    def checkpoint(self) -> None:
        """Persist policy, replay and full state atomically, then publish the policy and ack.

        Durable before visible: a crash between the two can never leave actors holding a
        version the restarted learner does not have."""
        self.version += 1
        policy = self.agent.published_policy
        save_policy(self.ckpt_dir / f"policy-{self.version:06d}.safetensors", policy, self.version,
                    {"kind": "rlpd", "updates": self.agent.critic_updates, "transitions": self.replay.received,
                     "actor": to_dict(self.cfg.actor), "config_hash": config_hash(self.cfg)})
        self.persist()
        msg = CheckpointMessage(self.version, policy.architecture(), policy.weights(), published_at=time.time())
        self.transport.publish(self.keys.checkpoints, msg.to_bytes())
        self._last_ckpt_t = self.clock()
        self._last_ckpt_updates = self.agent.critic_updates
        self._metrics_row()

    def _metrics_row(self) -> None:
        """One line of learner/metrics.jsonl per checkpoint (the rerun view's learner series,
        live and afterwards): wall stamp, updates, transitions, UTD achieved, version, losses."""
        received = self.replay.received
        row = {"stamp": time.time(), "since_start_s": round(time.monotonic() - self._started, 2),
               "updates": self.agent.critic_updates, "received": received,
               "utd_achieved": self.agent.critic_updates / max(1, received - self.lc.warmup_transitions),
               "version": self.version, **{k: float(v) for k, v in self.last_metrics.items()}}
        with open(self.out / "metrics.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")
        if self.view is not None:
            self.view.learner(row)

    def persist(self) -> None:
        persisted = {a: self.replay.contiguous_seq(a) for a in self.replay.seqs}
        if self.replay.persist(self.replay_dir, self.segments + 1, persisted) is not None:
            self.segments += 1
        tensors, agent_meta = self.agent.state_tensors()
        info = {"version": self.version, "segments": self.segments, "persisted": persisted,
                "normalized": self.normalized, "received": self.replay.received}
        data = stnp.save(tensors, metadata={"agent": json.dumps(agent_meta), "learner": json.dumps(info)})
        atomic_write_bytes(self.ckpt_dir / f"state-{self.version:06d}.safetensors", data)
        for old in sorted(self.ckpt_dir.glob("state-*.safetensors"))[:-2]:
            old.unlink()
        self.persisted = persisted
        self.ack()

    def ack(self) -> None:
        """What is persisted and what has arrived, as of now: the inbox is drained first, so an
        ack sent after a long update (the first, compiled one) does not report the arrivals of
        before it as all there is (the actors re-send what an ack a few seconds after their send
        still lacks)."""
        self.drain()
        arrived = {a: self.replay.contiguous_seq(a) for a in self.replay.seqs}
        updates = self.agent.critic_updates
        covered = self.lc.warmup_transitions + updates / max(1, self.lc.utd)  # what the updates pay for
        msg = Ack(self.incarnation, self.persisted, arrived, self.replay.received, updates, covered)
        self.transport.publish(self.keys.acks, msg.to_bytes())

    def counters(self) -> dict:
        return {
            "received": self.replay.received, "duplicates": self.replay.duplicates,
            "intervened": self.replay.intervened, "penalized": self.replay.penalized, "demo_size": len(self.replay.demo),
            "updates": self.agent.critic_updates, "version": self.version,
            "rejected": dict(self.rejections.counts), "resumed_from": self.resumed_from,
            "reward_version": self.reward_version,
            "freezes": self.freezes, "frozen_s": self.frozen_s, "frozen_now": sorted(self.frozen_by),
            "halted_by": self.halted_by,
            "resumed_transitions": self.resumed_transitions,
            "incarnation": self.incarnation, "orphaned_files": self.orphaned,
            "update_s": self.update_s, "resumed_updates": self.resumed_updates,  # time inside agent.update (this incarnation): updates/s is the learner's speed
            "compiled": self.agent.critic_loss.active and self.agent.actor_loss.active,
            "compile_fallback": self.agent.critic_loss.fallback or self.agent.actor_loss.fallback,
            "compile_speedup": round(self.agent.critic_loss.speedup, 3),  # eager / compiled, critic loss
            "compile_s": round(self.compile_s, 1),  # the warm-up's wall-clock
            "compile_isa": self.agent.critic_loss.isa,  # the compiled kernels' vector instructions
            **self.agent.gemm.as_status(),  # whose matrix products the critic ran, and both timings where measured
        }

    def beat(self) -> None:
        self._last_beat = self.clock()
        self.ack()
        self.transport.publish(self.keys.health("learner"), Heartbeat("learner", "learner", self.counters()).to_bytes())

    def run(self, should_stop: Callable[[], bool]) -> dict:
        """Loop until `should_stop()`; then drain, write the final checkpoint and return counters."""
        while not should_stop():
            if not self.step():
                time.sleep(0.002)  # nothing to do: don't spin a core the actors need
        self.drain(max_items=1_000_000)
        self.checkpoint()
        self.beat()
        if self.view is not None:
            self.view.close()
        return self.counters()
