"""Any Gymnasium env as an actor's env: flat state, actions in [-1, 1], typed step records.

Reward comes from the env; success from `info["is_success"]` when the env provides it
(False otherwise), or, with `success_from = "return"`, from the episode's return reaching
`success_return` (judged at the episode's last step: terminated or truncated). There is no arm model, so Π_C applies rejection, the box and the
rate limit only (`safety_context()` is None) and there is no protective stop.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

__all__ = ["GenericEnvAdapter", "EnvRewardTerms", "EnvVerdict", "EnvStepInfo"]


@dataclass(frozen=True)
class EnvRewardTerms:
    env: float  # the env's own reward
    total: float


@dataclass(frozen=True)
class EnvVerdict:
    success: bool
    reason: str  # "success" or "" (the env judged nothing else)


@dataclass(frozen=True)
class EnvStepInfo:
    step: int
    reward_terms: EnvRewardTerms
    verdict: EnvVerdict
    force_n: float = 0.0
    protective_stop: bool = False


class GenericEnvAdapter(gym.Wrapper):
    params = None  # no randomization record

    def __init__(self, env: gym.Env, success_from: str = "is_success", success_return: float = 0.0) -> None:
        super().__init__(env)
        if success_from not in ("is_success", "return"):
            raise ValueError(f"success_from must be 'is_success' or 'return', got {success_from!r}")
        self.success_from, self.success_return = success_from, float(success_return)
        self._return = 0.0
        if not isinstance(env.action_space, gym.spaces.Box):
            raise ValueError("only continuous (Box) action spaces are supported")
        self._low, self._high = env.action_space.low, env.action_space.high
        self._obs_space = env.observation_space
        dim = gym.spaces.flatdim(env.observation_space)
        self.observation_space = gym.spaces.Dict({"state": gym.spaces.Box(-np.inf, np.inf, (dim,), np.float32)})
        self.action_space = gym.spaces.Box(-1.0, 1.0, env.action_space.shape, np.float32)
        self._t = 0

    def _state(self, obs) -> dict[str, np.ndarray]:
        return {"state": gym.spaces.flatten(self._obs_space, obs).astype(np.float32)}

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._t, self._return = 0, 0.0
        return self._state(obs), info

    def step(self, action):
        a = np.asarray(action, np.float64).reshape(self._low.shape)
        scaled = self._low + (np.clip(a, -1, 1) + 1.0) * 0.5 * (self._high - self._low)
        obs, reward, terminated, truncated, info = self.env.step(scaled.astype(self.env.action_space.dtype))
        self._t += 1
        self._return += float(reward)
        if self.success_from == "return":
            success = bool(terminated or truncated) and self._return >= self.success_return
        else:
            success = bool(info.get("is_success", False))
        record = EnvStepInfo(self._t, EnvRewardTerms(float(reward), float(reward)),
                             EnvVerdict(success, "success" if success else ""))
        return self._state(obs), float(reward), terminated, truncated, {**info, "is_success": success, "record": record}

    def safety_context(self):
        return None

    def protective_stop(self, reason: str) -> None:  # no arm, no stop: Π_C never raises one here
        pass
