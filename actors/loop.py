"""The actor's episode loop, one control step top to bottom:

observe → hooks.before (meter turn, acks, operator authority, reset-owner check)
→ proposal (policy from the newest accepted checkpoint, swapped only here, at the
step boundary; or the operator's action) → residual composition → Π_C →
controller/physics (env.step) → hooks.after (faults, classifier reward, MCAP record,
meter charge, publish to the learner) → halt check.

Everything optional is an `ActorHook` (`hil.actors.hooks`); without hooks the loop
runs a policy or the skill alone (evaluation, demo recording).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace

import gymnasium as gym
import numpy as np
import torch

from hil.actors.compose import BaseSource, compose, policy_obs
from hil.actors.hooks import ActorHook, EpisodeEnd, EpisodeStart, Events, Hooks, StepDone, StepStart
from hil.actors.slot import PolicySlot
from hil.cell.protocol import safety_cell_of
from hil.config import ActorConfig
from hil.records import EpisodeRecord
from hil.residual import alpha_at, compose_residual, residual_equivalent
from hil.safety import SafetyLayer
from hil.vision import proprio

__all__ = ["ActorLoop", "ActorStats", "EpisodeCounts", "NextFeatures"]
log = logging.getLogger("hil.actor")


@dataclass
class ActorStats:
    steps: int = 0
    episodes: int = 0
    successes: int = 0
    estop_steps: int = 0
    episode_success: list[tuple[int, bool]] = field(default_factory=list)  # (steps so far, success)
    # (steps so far, takeovers, intervention steps, episode length) per episode
    interventions: list[tuple[int, int, int, int]] = field(default_factory=list)
    intervention_labels: int = 0  # operator steps in residual mode (their δa is a replay label)
    saturated_labels: int = 0  # of those, commands outside base + α·[−1, 1]: the label is clipped
    hold_steps: int = 0  # an operator held authority without a fresh command: the cell held still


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
        self._last = "operator" if authority == "hold" else authority  # a hold is inside its takeover


class ActorLoop:
    def __init__(self, actor_id: str, env: gym.Env, cfg: ActorConfig, safety: SafetyLayer, base: BaseSource,
                 slot: PolicySlot, deterministic: bool = False, seed: int = 0,
                 clock: Callable[[], float] = time.monotonic, reward_version: str = "",
                 halt: Callable[[], bool] = lambda: False) -> None:
        self.id, self.env, self.cfg, self.safety, self.base, self.slot = actor_id, env, cfg, safety, base, slot
        self.cell = safety_cell_of(env)  # safety_context() and protective_stop()
        self.hooks = Hooks()
        self._halt = halt  # a halt on the block's halt key
        self.deterministic, self.clock, self.seed = deterministic, clock, seed
        self.rng = np.random.default_rng(seed)
        self.torch_gen = torch.Generator().manual_seed(seed)
        self.residual = cfg.mode == "residual"
        self.reward_version = reward_version
        self.stats = ActorStats()
        self.events = Events(actor_id)  # the timeline; the builder gives it a transport
        self.halted = False
        self._observed_at = 0.0  # when the observation the next step acts on was taken (loop clock)
        cell_cfg = getattr(env.unwrapped, "cfg", None)
        self._control_period = 1.0 / getattr(cell_cfg, "control_hz", 10.0)
        self._horizon = int(getattr(cell_cfg, "max_episode_steps", 0)) if cfg.episode_clock else 0
        if cfg.episode_clock and self._horizon <= 0:
            raise ValueError("actor.episode_clock needs the insertion cell (its max_episode_steps)")

    @property
    def period_s(self) -> float:
        """The control period (s): one step's cell time."""
        return self._control_period

    def attach(self, hooks: Sequence[ActorHook]) -> None:
        """The actor's collaborators, with the loop's own `NextFeatures` among them where given."""
        self.hooks = Hooks(hooks)

    def halt_requested(self) -> bool:
        """True once the block's halt arrived or a signal stopped the actor (hooks wait on this)."""
        if not self.halted and self._halt():
            self.halted = True
        return self.halted

    # -- the episode ----------------------------------------------------------------------------
    def run_episode(self, episode: int, seed: int | None, max_steps: int | None = None) -> EpisodeRecord:
        start = self.hooks.begin(EpisodeStart(episode, seed))
        self.halted |= start.halted
        obs = start.obs if start.obs is not None else self.env.reset(seed=seed)[0]
        self._observed_at = self.clock()
        self.base.reset()
        self.safety.reset()
        self.safety.clear_stop()  # a new episode starts after the (modelled) reset procedure
        state, base = obs["state"], self.base(obs["state"])
        pobs = self.policy_obs(obs, base, 0)
        versions, ret, t, done, counts = {self.slot.version}, 0.0, 0, None, EpisodeCounts()
        next_tick = self.clock()
        while not self.halted:
            step = self.hooks.before(StepStart(episode, t, state, base, next_tick, _frames(obs),
                                               observed_at=self._observed_at))
            if not step.go:
                self.halted = True
                break  # halted by the keeper: the previous step was the last
            if self.slot.swap_if_newer():  # step boundary: the only place a policy changes
                versions.add(self.slot.version)
            next_tick = max(self.clock(), next_tick + self._control_period)
            done = self._step(step, pobs, max_steps)
            t = done.t
            counts.count(done.authority)
            ret += done.reward
            obs, state, base, pobs = done.obs, done.obs["state"], done.next_base, done.next_pobs
            if done.terminated or done.truncated or done.quota_hit or self.halt_requested():
                break
        return self._finish(episode, seed, t, done, ret, versions, counts)

    def _step(self, step: StepStart, pobs: np.ndarray, max_steps: int | None) -> StepDone:
        """proposal → residual composition → Π_C → env.step → hooks.after.

        The action's age is measured on the loop's clock from the observation it was computed
        from to the moment it goes to Π_C, less the time hooks held the simulated cell still
        (keeper leases, lockstep replies, the realtime tick): a slow policy, or an operator
        command that sat in its queue, ages it past the deadline and Π_C holds instead."""
        authority, base = step.authority, step.base
        ready = self.clock()
        if authority in ("estop", "hold"):  # nobody's action: the cell holds still
            if authority == "estop":
                self.cell.protective_stop("E-stop (operator)")
            policy_action = np.zeros(self.safety.act_dim, np.float32)
            proposal = np.zeros(self.safety.act_dim, np.float32)
        elif authority == "operator":
            proposal = step.operator_action
            if self.residual:
                alpha = alpha_at(self.cfg.residual_alpha, base.phase_index)
                policy_action = residual_equivalent(proposal, base.action, alpha)
                # A label the residual cannot express: its composition differs from what was sent.
                self.stats.intervention_labels += 1
                self.stats.saturated_labels += bool(np.any(np.abs(
                    compose_residual(base.action, policy_action, alpha) - proposal) > 1e-4))
            else:
                policy_action = proposal.copy()
        else:
            policy_action = self._policy_action(pobs)
            ready = self.clock()
            proposal = compose(self.cfg.mode, base, policy_action, self.cfg.residual_alpha)
        send = self.clock()
        age = max(0.0, send - step.observed_at - step.paused_s)
        if authority == "policy" and base.chunk_rejected and self.cfg.mode != "policy":
            # The chunk under this step came later than the deadline: as old as its inference, and
            # never younger than the deadline, so Π_C rejects it as stale and holds.
            age = max(age, base.chunk_latency_s, np.nextafter(self.safety.cfg.deadline_s, np.inf))
        queue = send - (step.command_stamp if authority == "operator" and step.command_stamp else ready)
        if authority == "operator":
            age = max(age, queue)  # the command itself is at least as old as its time in the queue
        projection = self.safety.project(proposal, self.cell.safety_context(), age_s=age)
        if projection.flags.protective_stop:
            self.cell.protective_stop(self.safety.stop_reason)
        obs2, reward, terminated, truncated, info = self.env.step(projection.sent.astype(np.float32))
        self._observed_at = self.clock()
        t = step.t + 1
        quota_hit = max_steps is not None and self.stats.steps + 1 >= max_steps
        if authority == "estop":  # E-stop and hold steps are nobody's action: kept out of replay and the quota
            self.stats.estop_steps += 1
        elif authority == "hold":
            self.stats.hold_steps += 1
        else:
            self.stats.steps += 1
        done = StepDone(step.episode, t, authority, step.state, base, pobs, policy_action, proposal, projection,
                        obs2, float(reward), bool(terminated), bool(truncated), info["record"],
                        bool(info["is_success"]), self.slot.version, t * self._control_period,
                        quota_hit=quota_hit, action_age_s=age, queue_delay_s=max(0.0, queue))
        done = self.hooks.after(done)
        return done if done.next_pobs is not None else self.next_features(done)

    def next_features(self, done: StepDone) -> StepDone:
        """The base action and policy observation after a step, from the observation as the hooks
        before `NextFeatures` left it. The skill's phase machine advances here, once per state."""
        base2 = self.base(done.obs["state"])
        return replace(done, next_base=base2, next_pobs=self.policy_obs(done.obs, base2, done.t))

    def policy_obs(self, obs: dict, base, t: int) -> np.ndarray:
        """What the transition carries for an observation at step t: `compose.policy_obs`; with
        image features, proprioception in place of the state and every view's features after
        it (the policy reads the first `slot.obs_dim`: view 0)."""
        vision = self.slot.vision
        if vision is None:
            return policy_obs(obs["state"], base, self.residual, self._clock_at(t))
        head = policy_obs(proprio(obs["state"]), base, self.residual, self._clock_at(t))
        return np.concatenate([head, vision.views(obs)])

    def _finish(self, episode: int, seed: int | None, t: int, done: StepDone | None, ret: float,
                versions: set[int], counts: EpisodeCounts) -> EpisodeRecord:
        params = getattr(self.env.unwrapped, "params", None)
        end = self.hooks.end(EpisodeEnd(
            self.id, episode, seed, t, bool(done.success) if done else False,
            done.record.verdict.reason if done else "", ret, tuple(versions),
            asdict(params) if params is not None else {}, counts.takeovers, counts.operator_steps,
            counts.estop_steps, self.reward_version, t * self._control_period,
            last_prob=done.classifier_prob if done else -1.0, halted=self.halted))
        self.halted |= end.halted
        summary = end.record()
        self.stats.episodes += 1
        self.stats.successes += int(summary.success)
        self.stats.episode_success.append((self.stats.steps, summary.success))
        self.stats.interventions.append((self.stats.steps, counts.takeovers, counts.operator_steps, t))
        return summary

    def counters(self) -> dict:
        """The loop's own counters, with every hook's keys at their idle values (each hook's
        `counters()` overrides its own: see `hil.actors.process.status`)."""
        return {
            "steps": self.stats.steps, "episodes": self.stats.episodes, "successes": self.stats.successes,
            "mcap_steps": 0, "checkpoint_version": self.slot.version,
            "swapped_versions": [v for v, _ in self.slot.swaps], "stale_checkpoints": self.slot.stale,
            "rejected": dict(self.slot.rejections.counts), "sent_transitions": 0, "sent_batches": 0,
            "resent_batches": 0, "unacked_transitions": 0, "restored_batches": 0, "flow_wait_s": 0.0,
            "projection_counts": dict(self.safety.counts),
            "estop_steps": self.stats.estop_steps, "quarantined_steps": 0, "operator": {}, "operator_rejected": {},
            "reward_version": self.reward_version, "reward_events": {}, "metered_ticks": 0, "keeper_wait_s": 0.0,
            "vision_bad_frames": self.slot.vision.bad_frames if self.slot.vision is not None else 0,
            "hold_steps": self.stats.hold_steps, "intervention_labels": self.stats.intervention_labels, "saturated_labels": self.stats.saturated_labels,
            "keeper_resent": 0, "keeper_resynced": 0, "keeper_stale_grants": 0, "keeper_lease_waits": 0, "classifier_disagreement": 0, "classifier_steps": 0,
        }

    # -- the policy's proposal ------------------------------------------------------------------
    def _clock_at(self, t: int) -> float | None:
        """The episode clock the policy sees at step t (None when actor.episode_clock is off)."""
        return t / self._horizon if self._horizon else None

    def _policy_action(self, pobs: np.ndarray) -> np.ndarray:
        n = self.safety.act_dim
        if self.cfg.mode == "nominal":
            return np.zeros(n, np.float32)
        if self.slot.policy is None:
            # Exploration before the first checkpoint, in training only: an evaluation (deterministic)
            # of "no policy" is the zero action it is reported as.
            if self.cfg.mode == "policy" and not self.deterministic and self.stats.steps < self.cfg.random_steps:
                return self.rng.uniform(-1, 1, n).astype(np.float32)
            return np.zeros(n, np.float32)  # residual zero: the base acts alone until a checkpoint
        return self.slot.policy.act(pobs[:self.slot.obs_dim], deterministic=self.deterministic,
                                    generator=self.torch_gen)


def _frames(obs: dict) -> dict:
    return {k: v for k, v in obs.items() if k != "state"}


class NextFeatures(ActorHook):
    """Where, among the after-step hooks, the next policy observation is computed: after the
    hooks that change the observation (faults), before those that record or send it."""

    RANK = {"after": 30}

    def __init__(self, loop: ActorLoop) -> None:
        self.loop = loop

    def after(self, step: StepDone) -> StepDone:
        return self.loop.next_features(step)
