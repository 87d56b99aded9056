"""Proposal sources and residual composition: a = a_base + α(phase)·δa, then Π_C.

The learner's action space is the policy's output: the full action in policy mode,
δa in residual mode. Residual policies also see the base action and the skill
phase (one-hot), so `policy_obs` is state ⊕ base ⊕ phase there; with
`actor.episode_clock` every mode also sees t / max_episode_steps. With δa = 0 the
composition returns the base action exactly (residual-zero rollback).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hil.cell.skill import NominalSkill
from hil.chunking import ChunkExecutor
from hil.policy import PolicyNet
from hil.residual import alpha_at, compose_residual, phase_one_hot, residual_features

__all__ = ["BaseAction", "BaseSource", "compose", "policy_obs", "phase_one_hot"]

@dataclass(frozen=True)
class BaseAction:
    action: np.ndarray  # (4,) float32
    phase: str
    phase_index: int
    # Under a chunk policy (hil.chunking): steps since the observation the oldest acting chunk
    # was planned from (-1: no chunk), this step's inference time (s), and whether its chunk
    # came later than the deadline and was rejected (Π_C then holds the arm).
    chunk_age_steps: int = -1
    chunk_latency_s: float = 0.0
    chunk_rejected: bool = False


class BaseSource:
    """The action under a residual: the nominal skill (with its phase), a frozen BC policy, or
    an approved action-chunking checkpoint played by its `ChunkExecutor` ("act")."""

    def __init__(self, kind: str, skill: NominalSkill | None = None, bc: PolicyNet | None = None,
                 act_dim: int = 4, chunks: ChunkExecutor | None = None) -> None:
        if kind not in ("nominal", "bc", "act", "none"):
            raise ValueError(f"residual base must be 'nominal', 'bc' or 'act', got {kind!r}")
        if kind == "bc" and bc is None:
            raise ValueError("a BC base needs actor.base_checkpoint")
        if kind == "act" and chunks is None:
            raise ValueError("an ACT base needs actor.base_checkpoint (an action-chunking policy file)")
        self.kind, self.skill, self.bc, self.act_dim, self.chunks = kind, skill or NominalSkill(), bc, act_dim, chunks

    def reset(self) -> None:
        self.skill.reset()
        if self.chunks is not None:
            self.chunks.reset()

    def __call__(self, state: np.ndarray) -> BaseAction:
        """One call per state: the skill's phase machine (and the chunk executor) advance here."""
        if self.kind == "none":
            return BaseAction(np.zeros(self.act_dim, np.float32), "none", -1)
        skill_action = self.skill.act(state)  # the phase is tracked even under a learned base
        if self.kind == "act":
            step = self.chunks.step(state)
            return BaseAction(step.action, self.skill.phase_name, int(self.skill.phase), step.age_steps,
                              step.latency_s, step.rejected)
        action = self.bc.act(state, deterministic=True) if self.kind == "bc" else skill_action
        return BaseAction(np.asarray(action, np.float32), self.skill.phase_name, int(self.skill.phase))


def policy_obs(state: np.ndarray, base: BaseAction, residual: bool, clock: float | None = None) -> np.ndarray:
    """state (S,) [⊕ base action (4) ⊕ phase one-hot (4) in residual mode] [⊕ clock (1), 0..1]."""
    if residual:
        return residual_features(state, base.action, base.phase_index, clock)
    if clock is not None:
        return np.concatenate([np.asarray(state, np.float32), np.array([clock], np.float32)], dtype=np.float32)
    return np.asarray(state, np.float32)


def compose(mode: str, base: BaseAction, policy_action: np.ndarray, alpha: tuple[float, ...]) -> np.ndarray:
    """The proposal handed to Π_C for one step (4,)."""
    if mode == "policy":
        return np.asarray(policy_action, np.float32)
    if mode == "nominal":
        return base.action
    return compose_residual(base.action, policy_action, alpha_at(alpha, base.phase_index))
