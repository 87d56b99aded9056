"""Build an actor's components from config: env, Π_C, base source, policy slot."""

from __future__ import annotations

from dataclasses import replace

import gymnasium as gym
import numpy as np

from hil.actors.compose import BaseSource
from hil.actors.generic import GenericEnvAdapter
from hil.actors.slot import PolicySlot
from hil.cell import NominalSkill
from hil.chunking import ChunkExecution, ChunkExecutor, is_chunk_policy, load_chunk_policy
from hil import ENV_ID
from hil.config import HilConfig
from hil.policy import load_policy, make_stock_env, policy_dims
from hil.safety import SafetyLayer

__all__ = ["make_env", "make_components", "dims", "chunk_executor", "chunk_execution_of", "base_source",
           "demo_base_actions", "check_chunk_layout", "semantic_scale"]



def make_env(cfg: HilConfig, slice_name: str | None = None) -> gym.Env:
    if cfg.actor.env_id == ENV_ID:
        cell = cfg.cell if slice_name is None else replace(cfg.cell, slice=slice_name)
        return gym.make(ENV_ID, config=cell, disable_env_checker=True)
    if cfg.actor.mode != "policy":
        raise ValueError(f"env {cfg.actor.env_id!r}: residual and nominal modes need the insertion cell's skill")
    env = make_stock_env(cfg.actor.env_id, cfg.actor.env_kwargs)
    return GenericEnvAdapter(env, cfg.actor.success_from, cfg.actor.success_return, cfg.actor.env_id)


def dims(cfg: HilConfig) -> tuple[int, int]:
    """(policy observation size, action size) for this config; with `vision.encoder` the policy
    sees proprioception and one view's image features (hil.vision)."""
    if cfg.vision.enabled:
        from hil.vision import image_features_of, vision_dims

        return vision_dims(cfg, image_features_of(cfg))[0], 4
    return policy_dims(cfg.actor.mode, cfg.actor.env_id, cfg.actor.episode_clock, cfg.actor.env_kwargs)


def chunk_execution_of(cfg: HilConfig, manifest: dict) -> ChunkExecution:
    """The checkpoint's own execution, with `actor.chunk_horizon` (> 0) overriding its horizon."""
    ex = manifest.get("execution", {})
    horizon = cfg.actor.chunk_horizon or int(ex.get("horizon", 1))
    return ChunkExecution(int(manifest.get("chunk", 1)), horizon, bool(ex.get("ensemble", False)),
                          float(ex.get("ensemble_m", 0.1)))


def chunk_executor(cfg: HilConfig, deadline_s: float | None = None) -> ChunkExecutor:
    """The executor of `actor.base_checkpoint`, an action-chunking policy file, checked against
    the cell: its observation layout must be the cell's."""
    path = cfg.actor.base_checkpoint
    if not path:
        raise ValueError("actor.residual_base = 'act' needs actor.base_checkpoint (an action-chunking policy file)")
    net, manifest = load_chunk_policy(path)
    check_chunk_layout(path, manifest)
    for _ in range(3):  # first passes build the numpy snapshot and warm caches: not on the first step's clock
        net.predict(np.zeros(net.obs_dim, np.float32))
    deadline = cfg.cell.safety.deadline_s if deadline_s is None else deadline_s
    scale = semantic_scale(manifest, cfg.cell) if cfg.actor.chunk_rescale else None
    return ChunkExecutor(net, chunk_execution_of(cfg, manifest), deadline, scale=scale)


def semantic_scale(manifest: dict, cell) -> np.ndarray:
    """(4,) factors that turn the checkpoint's normalized actions, as its demos meant them (scales
    per step at their control rate), into the cell's: displacement per second is kept."""
    sem = manifest.get("action_semantics", {})
    rate = float(sem.get("control_hz", cell.control_hz)) / cell.control_hz  # more steps per second: less each
    pos = float(sem.get("scale_pos_m", cell.action.scale_pos_m)) / cell.action.scale_pos_m
    yaw = float(sem.get("scale_yaw_rad", cell.action.scale_yaw_rad)) / cell.action.scale_yaw_rad
    return np.array([pos * rate] * 3 + [yaw * rate], np.float32)


def check_chunk_layout(path: str, manifest: dict) -> None:
    """Refuse a chunk policy trained on another observation layout, naming both."""
    from hil.cell.layout import STATE_LAYOUT

    theirs = [tuple(x) for x in manifest.get("obs_layout", [])]
    mine = [tuple(x) for x in STATE_LAYOUT]
    if theirs != mine:
        fmt = lambda lay: ", ".join(f"{n}[{k}]" for n, k in lay) or "none recorded"  # noqa: E731
        raise ValueError(f"{path}: observation layout {fmt(theirs)} is not the cell's {fmt(mine)}")


def base_source(cfg: HilConfig, act_dim: int = 4, deadline_s: float | None = None) -> BaseSource:
    """The action under the policy for the config's actor mode: the skill, a BC policy or an
    approved chunk policy under a residual; in mode "nominal" the skill, or with residual_base
    "act" the chunk policy acting alone (an ACT baseline); nothing in policy mode."""
    ac = cfg.actor
    bc = load_policy(ac.base_checkpoint)[0] if ac.mode == "residual" and ac.residual_base == "bc" else None
    kind = ac.residual_base if ac.mode == "residual" else ("nominal" if ac.mode == "nominal" else "none")
    if ac.mode == "nominal" and ac.residual_base == "act":
        kind = "act"
    chunks = chunk_executor(cfg, deadline_s) if kind == "act" else None
    return BaseSource(kind, NominalSkill(cfg.cell.action, cfg.cell.skill), bc, act_dim, chunks)


def demo_base_actions(cfg: HilConfig):
    """For a residual over an ACT base: steps → (N, 4) the chunk policy's actions along a recorded
    episode's states (a fresh executor walks it, with no deadline), which replace the base actions
    the demos were recorded with; None for any other base (the recorded ones are right)."""
    if cfg.actor.mode != "residual" or cfg.actor.residual_base != "act":
        return None
    base = base_source(cfg, deadline_s=float("inf"))

    def walk(steps: list[dict]) -> np.ndarray:
        base.reset()
        return np.stack([base(np.asarray(s["obs"], np.float32)).action for s in steps])

    return walk


def make_components(cfg: HilConfig, slice_name: str | None = None, policy_file: str = ""):
    from hil.vision import image_features_of, vision_dims

    vision = image_features_of(cfg)  # read and hashed once here
    env = make_env(cfg, slice_name)
    obs_dim, act_dim = (vision_dims(cfg, vision)[0], 4) if vision is not None else dims(cfg)
    safety = SafetyLayer(cfg.cell.safety, act_dim=act_dim)
    ac = cfg.actor
    base = base_source(cfg, act_dim)
    policy, version = None, 0
    if policy_file and not is_chunk_policy(policy_file):  # a chunk policy is a base (base_source), not the slot's
        policy, version, _ = load_policy(policy_file)
        if (policy.obs_dim, policy.act_dim) != (obs_dim, act_dim):
            raise ValueError(f"{policy_file}: policy is {policy.obs_dim}→{policy.act_dim}, "
                             f"mode {ac.mode!r} needs {obs_dim}→{act_dim}")
        mine = vision.encoder.sha256 if vision is not None else ""
        if policy.encoder_sha256 != mine:
            raise ValueError(f"{policy_file}: trained on image encoder {policy.encoder_sha256[:12] or 'none'}, "
                             f"this config's is {mine[:12] or 'none'}")
        # One pass now: a network's first one is slow (allocation, kernel choice; tens of ms on a
        # loaded host) and in the first step it would miss Π_C's deadline and be held.
        policy.act(np.zeros(obs_dim, np.float32))
    slot = PolicySlot(obs_dim, act_dim, cfg.transport.max_message_bytes, policy, version, vision)
    return env, safety, base, slot

