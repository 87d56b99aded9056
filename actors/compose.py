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

from hil.cell.skill import NominalSkill, Phase
from hil.policy import PolicyNet

__all__ = ["BaseAction", "BaseSource", "compose", "policy_obs", "phase_one_hot"]

_PHASES = len(Phase)


@dataclass(frozen=True)
class BaseAction:
    action: np.ndarray  # (4,) float32
    phase: str
    phase_index: int


def phase_one_hot(index: int) -> np.ndarray:
    v = np.zeros(_PHASES, np.float32)
    if 0 <= index < _PHASES:
        v[index] = 1.0
    return v


class BaseSource:
    """The action under a residual: the nominal skill (with its phase) or a frozen BC policy."""

    def __init__(self, kind: str, skill: NominalSkill | None = None, bc: PolicyNet | None = None,
                 act_dim: int = 4) -> None:
        if kind not in ("nominal", "bc", "none"):
            raise ValueError(f"residual base must be 'nominal' or 'bc', got {kind!r}")
        if kind == "bc" and bc is None:
            raise ValueError("a BC base needs actor.base_checkpoint")
        self.kind, self.skill, self.bc, self.act_dim = kind, skill or NominalSkill(), bc, act_dim

    def reset(self) -> None:
        self.skill.reset()

    def __call__(self, state: np.ndarray) -> BaseAction:
        """One call per state: the skill's phase machine advances here."""
        if self.kind == "none":
            return BaseAction(np.zeros(self.act_dim, np.float32), "none", -1)
        skill_action = self.skill.act(state)  # the phase is tracked even under a BC base
        action = self.bc.act(state, deterministic=True) if self.kind == "bc" else skill_action
        return BaseAction(np.asarray(action, np.float32), self.skill.phase_name, int(self.skill.phase))


def policy_obs(state: np.ndarray, base: BaseAction, residual: bool, clock: float | None = None) -> np.ndarray:
    """state (S,) [⊕ base action (4) ⊕ phase one-hot (4) in residual mode] [⊕ clock (1), 0..1]."""
    parts = [np.asarray(state, np.float32)]
    if residual:
        parts += [base.action, phase_one_hot(base.phase_index)]
    if clock is not None:
        parts.append(np.array([clock], np.float32))
    return np.concatenate(parts, dtype=np.float32) if len(parts) > 1 else parts[0]


def compose(mode: str, base: BaseAction, policy_action: np.ndarray, alpha: tuple[float, ...]) -> np.ndarray:
    """The proposal handed to Π_C for one step (4,)."""
    if mode == "policy":
        return np.asarray(policy_action, np.float32)
    if mode == "nominal":
        return base.action
    a = alpha[base.phase_index] if 0 <= base.phase_index < len(alpha) else alpha[-1]
    return (base.action + np.float32(a) * np.asarray(policy_action, np.float32)).astype(np.float32)
