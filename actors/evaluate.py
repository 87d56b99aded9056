"""Evaluation and demo recording on the actor's own loop (no transport, no learning).

`evaluate` runs a policy file (or the baseline skill) deterministically through Π_C
and returns the evaluator's success with a 95 % Wilson interval.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import gymnasium as gym
import numpy as np

from hil.actors.build import make_components
from hil.actors.loop import ActorLoop
from hil.actors.recording import Recorder
from hil import ENV_ID
from hil.config import HilConfig, VisionConfig
from hil.seeds import seed_range
from hil.chunking import is_chunk_policy
from hil.policy import load_policy, one_torch_thread
from hil.stats import SuccessRow, wilson_interval

__all__ = ["evaluate", "run_episodes", "config_for_policy", "record_demos", "recording_loop", "success_row_of"]


def config_for_policy(cfg: HilConfig, policy_file: str) -> HilConfig:
    """The actor mode a policy file was trained for, from its manifest ("" → the nominal skill, or
    in a stock Gymnasium env, which has no skill, the zero action). Image features only for a
    policy trained on them (its encoder must then be the config's): the skill, an ACT base and
    every state policy (the arms') run without the encoder. An evaluation sends no transitions,
    so it encodes only view 0, the one the policy reads (the same features, half the encoder's work)."""
    state_only = replace(cfg, vision=VisionConfig())
    if not policy_file:
        return replace(state_only, actor=replace(cfg.actor, mode="nominal" if cfg.actor.env_id == ENV_ID else "policy",
                                                 residual_base="nominal"))
    if is_chunk_policy(policy_file):  # an action-chunking checkpoint is a base: it acts alone
        return replace(state_only, actor=replace(cfg.actor, mode="nominal", residual_base="act",
                                                 base_checkpoint=str(policy_file)))
    net, _, manifest = load_policy(Path(policy_file))
    actor = manifest.get("actor", {"mode": manifest.get("mode", "policy")})
    fields = {k: (tuple(v) if isinstance(v, list) else v) for k, v in actor.items() if hasattr(cfg.actor, k)}
    seen = replace(cfg, vision=replace(cfg.vision, views=1)) if net.encoder_sha256 else state_only
    return replace(seen, actor=replace(cfg.actor, **fields))


def recording_loop(name: str, env, cfg: HilConfig, safety, base, slot, out_dir: Path | None,
                   seed: int) -> ActorLoop:
    """A deterministic actor loop with no transport; it records MCAP files when given a folder."""
    loop = ActorLoop(name, env, cfg.actor, safety, base, slot, deterministic=True, seed=seed)
    if out_dir is not None:
        loop.attach([Recorder(name, Path(out_dir), loop.events, cfg.actor.record_frames_every)])
    return loop


def run_episodes(run_cfg: HilConfig, policy_file: str, slice_name: str, episodes: int, seed0: int,
                 out_dir: Path | None = None, hooks=None, progress=None, name: str = "eval",
                 episode0: int = 0) -> tuple[list, ActorLoop]:
    """Episodes episode0 + i + 1 (i = 0..n-1) on seeds seed0 + i, in `run_cfg`'s actor mode as given. `hooks(env, loop)`
    returns extra ActorHooks (a calibration probe, a gain schedule, a meter) beside the recorder."""
    env, safety, base, slot = make_components(run_cfg, slice_name, policy_file)
    loop = recording_loop(name, env, run_cfg, safety, base, slot, out_dir, seed0)
    if hooks is not None:
        loop.attach([*loop.hooks.hooks, *hooks(env, loop)])
    records = []
    try:
        with one_torch_thread():
            for i in range(episodes):
                records.append(loop.run_episode(episode0 + i + 1, seed0 + i))
                if progress:
                    progress(i + 1, episodes, loop.stats.successes)
    finally:
        env.close()
    return records, loop


def evaluate(cfg: HilConfig, policy_file: str, slice_name: str, episodes: int, seed0: int = seed_range("evaluation").start,
             out_dir: Path | None = None, progress=None, hooks=None, run_cfg: HilConfig | None = None,
             episode0: int = 0) -> SuccessRow:
    """Success with its Wilson interval; the actor mode comes from the policy file unless `run_cfg` is given.
    `episode0`: the episodes are numbered from episode0 + 1 (a later batch into the same folder)."""
    records, loop = run_episodes(run_cfg or config_for_policy(cfg, policy_file), policy_file, slice_name, episodes,
                                 seed0, out_dir, hooks, progress, episode0=episode0)
    reasons: dict[str, int] = {}
    for ep in records:
        reasons[ep.verdict_reason] = reasons.get(ep.verdict_reason, 0) + 1
    k = loop.stats.successes
    steps = sum(ep.steps for ep in records)
    return SuccessRow(slice_name, policy_file or _null_policy(cfg), episodes, k, wilson_interval(k, episodes),
                      steps / max(1, episodes), reasons)


def _null_policy(cfg: HilConfig) -> str:
    return "nominal skill" if cfg.actor.env_id == ENV_ID else "zero action"


def success_row_of(folder: Path, slice_name: str, policy: str) -> SuccessRow:
    """The SuccessRow of an evaluation already on disk (its closed episode records), as
    `evaluate` returned it when it ran."""
    from hil.records import read_episode

    records = [rec for rec in (read_episode(f)[1] for f in sorted(Path(folder).glob("ep-*.mcap"))) if rec]
    reasons: dict[str, int] = {}
    for rec in records:
        reasons[rec["verdict_reason"]] = reasons.get(rec["verdict_reason"], 0) + 1
    k, n = sum(bool(rec["success"]) for rec in records), len(records)
    return SuccessRow(slice_name, policy or "nominal skill", n, k, wilson_interval(k, n),
                      sum(rec["steps"] for rec in records) / max(1, n), reasons)


class ExecutionNoise(gym.ActionWrapper):
    """DART (Laskey et al. 2017): the cell executes the demonstrator's action plus Gaussian noise
    (σ, normalized units) while the record keeps what the demonstrator sent, so the demos show
    how the skill corrects the drift an imitator will make."""

    def __init__(self, env: gym.Env, sigma: float, seed: int) -> None:
        super().__init__(env)
        self.sigma, self.rng = sigma, np.random.default_rng(seed)

    def action(self, action):
        noisy = action + self.sigma * self.rng.standard_normal(np.shape(action))
        return np.clip(noisy, -1.0, 1.0).astype(np.float32)


def record_demos(cfg: HilConfig, out: Path, episodes: int, only_success: bool = True, seed: int = 0,
                 max_attempts: int | None = None, progress=None, execution_noise: float = 0.0) -> int:
    """Record nominal-skill episodes to out/ep-*.mcap; keeps only successes when asked. Returns kept.
    `execution_noise` > 0: DART demos (`ExecutionNoise`)."""
    if execution_noise < 0:
        raise ValueError(f"execution noise must be ≥ 0, got {execution_noise}")
    # A vision block's learner encodes the demos' frames: every step's, the reset's included.
    frames_every = 1 if cfg.vision.enabled or cfg.reward.sparse else cfg.actor.record_frames_every
    run_cfg = replace(cfg, vision=VisionConfig(), actor=replace(cfg.actor, mode="nominal", residual_base="nominal",
                                                                record_frames_every=frames_every))
    env, safety, base, slot = make_components(run_cfg)
    if execution_noise > 0:
        env = ExecutionNoise(env, execution_noise, seed)
    loop = recording_loop("demo", env, run_cfg, safety, base, slot, Path(out), seed)
    kept, attempt, steps = 0, 0, 0
    limit = max_attempts or episodes * 50
    try:
        while kept < episodes and attempt < limit:
            attempt += 1
            ep = loop.run_episode(attempt, seed + attempt)
            steps += ep.steps
            path = Path(out) / f"ep-{attempt:06d}.mcap"
            if only_success and not ep.success:
                path.unlink(missing_ok=True)
                continue
            kept += 1
            if progress:
                progress(kept, episodes, attempt)
    finally:
        env.close()
    # What the demos cost to collect, discarded attempts included (hil.budgets.arms.sources).
    (Path(out) / "collection.json").write_text(json.dumps(
        {"attempts": attempt, "kept": kept, "steps": steps, "slice": cfg.cell.slice, "first_seed": seed + 1,
         "execution_noise": execution_noise,
         "period_s": 1.0 / cfg.cell.control_hz}, indent=1))
    if kept < episodes:
        raise RuntimeError(f"only {kept} successful demos in {attempt} attempts on slice {cfg.cell.slice}")
    return kept
