"""Build an actor's components from config: env, Π_C, base source, policy slot."""

from __future__ import annotations

from dataclasses import replace

import gymnasium as gym

from hil.actors.compose import BaseSource
from hil.actors.generic import GenericEnvAdapter
from hil.actors.slot import PolicySlot
from hil.cell import NominalSkill
from hil import ENV_ID
from hil.config import HilConfig
from hil.policy import load_policy, policy_dims
from hil.safety import SafetyLayer

__all__ = ["make_env", "make_components", "dims"]



def make_env(cfg: HilConfig, slice_name: str | None = None) -> gym.Env:
    if cfg.actor.env_id == ENV_ID:
        cell = cfg.cell if slice_name is None else replace(cfg.cell, slice=slice_name)
        return gym.make(ENV_ID, config=cell, disable_env_checker=True)
    if cfg.actor.mode != "policy":
        raise ValueError(f"env {cfg.actor.env_id!r}: residual and nominal modes need the insertion cell's skill")
    try:
        env = gym.make(cfg.actor.env_id)
    except (gym.error.Error, ImportError, ModuleNotFoundError) as exc:  # unknown id, missing extras
        raise ValueError(f"actor.env_id {cfg.actor.env_id!r}: {exc}") from None
    return GenericEnvAdapter(env, cfg.actor.success_from, cfg.actor.success_return)


def dims(cfg: HilConfig) -> tuple[int, int]:
    """(policy observation size, action size) for this config."""
    return policy_dims(cfg.actor.mode, cfg.actor.env_id, cfg.actor.episode_clock)


def make_components(cfg: HilConfig, slice_name: str | None = None, policy_file: str = ""):
    env = make_env(cfg, slice_name)
    obs_dim, act_dim = dims(cfg)
    safety = SafetyLayer(cfg.cell.safety, act_dim=act_dim)
    ac = cfg.actor
    bc = load_policy(ac.base_checkpoint)[0] if ac.mode == "residual" and ac.residual_base == "bc" else None
    base_kind = ac.residual_base if ac.mode == "residual" else ("nominal" if ac.mode == "nominal" else "none")
    base = BaseSource(base_kind, NominalSkill(cfg.cell.action, cfg.cell.skill), bc, act_dim)
    policy, version = None, 0
    if policy_file:
        policy, version, _ = load_policy(policy_file)
        if (policy.obs_dim, policy.act_dim) != (obs_dim, act_dim):
            raise ValueError(f"{policy_file}: policy is {policy.obs_dim}→{policy.act_dim}, "
                             f"mode {ac.mode!r} needs {obs_dim}→{act_dim}")
    slot = PolicySlot(obs_dim, act_dim, cfg.transport.max_message_bytes, policy, version)
    return env, safety, base, slot

