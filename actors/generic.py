"""Any Gymnasium env as an actor's env: a "state" vector and frames, actions in [-1, 1], typed
step records.

The observation is split by `hil.env_spaces`: numbers (a Box, or the non-image leaves of a Dict
observation) are flattened into "state", images stay (H, W, 3) frames beside it. Reward comes
from the env. Success comes from an info key the card names (`env_success`: "is_success",
"succeed", …; False while the env does not set it, and an error once a whole episode never
set it), or, with "return", from the episode's return reaching `success_return` (judged at the
episode's last step: terminated or truncated). There is no arm model, so Π_C applies
rejection, the box and the rate limit only (`safety_context()` is None) and there is no
protective stop. An exception inside the env's reset or step is an `EnvFailure`: one line with
the env id and the exception, saying the env failed and not hil.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from hil.env_spaces import EnvFailure, EnvProblem, split_observation_space

__all__ = ["GenericEnvAdapter", "EnvRewardTerms", "EnvVerdict", "EnvStepInfo", "EnvFailure", "RETURN_SUCCESS"]

RETURN_SUCCESS = "return"  # success_from: the episode's return, not an info key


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

    def __init__(self, env: gym.Env, success_from: str = "is_success", success_return: float = 0.0,
                 env_id: str = "") -> None:
        super().__init__(env)
        if not success_from.strip():
            raise ValueError("success_from must name an info key (is_success, succeed, …) or be 'return'")
        self.success_from, self.success_return = success_from, float(success_return)
        self.env_id = env_id or getattr(env.spec, "id", type(env.unwrapped).__name__)
        self._return = 0.0
        self._key_seen = self._episode_done = False
        if not isinstance(env.action_space, gym.spaces.Box):
            raise ValueError(f"env {self.env_id!r}: only continuous (Box) action spaces are supported, "
                             f"got {type(env.action_space).__name__}")
        self._low, self._high = env.action_space.low, env.action_space.high
        self.split = split_observation_space(env.observation_space)
        if self.split.state_dim == 0:
            raise ValueError(f"env {self.env_id!r}: its observation holds only images "
                             f"({', '.join(self.split.image_names)}); hil's policies read a state vector")
        self.observation_space = self.split.observation_space()
        self.action_space = gym.spaces.Box(-1.0, 1.0, env.action_space.shape, np.float32)
        self._t = 0

    @property
    def image_names(self) -> tuple[str, ...]:
        """The frames each observation carries beside "state" (recorded as camera frames)."""
        return self.split.image_names

    def reset(self, **kwargs):
        self._check_success_key()
        try:
            obs, info = self.env.reset(**kwargs)
        except Exception as exc:  # noqa: BLE001 - the user's env: any exception is the env's
            raise EnvFailure(self.env_id, "reset", exc) from exc
        self._t, self._return, self._episode_done = 0, 0.0, False
        return self.split.split(obs), info

    def step(self, action):
        a = np.asarray(action, np.float64).reshape(self._low.shape)
        scaled = self._low + (np.clip(a, -1, 1) + 1.0) * 0.5 * (self._high - self._low)
        try:
            obs, reward, terminated, truncated, info = self.env.step(scaled.astype(self.env.action_space.dtype))
        except Exception as exc:  # noqa: BLE001
            raise EnvFailure(self.env_id, f"step {self._t + 1}", exc) from exc
        self._t += 1
        self._return += float(reward)
        if self.success_from == RETURN_SUCCESS:
            success = bool(terminated or truncated) and self._return >= self.success_return
        else:
            self._key_seen = self._key_seen or self.success_from in info
            success = bool(info.get(self.success_from, False))
        self._episode_done = bool(terminated or truncated)
        record = EnvStepInfo(self._t, EnvRewardTerms(float(reward), float(reward)),
                             EnvVerdict(success, "success" if success else ""))
        self._last_info_keys = tuple(info)
        return (self.split.split(obs), float(reward), terminated, truncated,
                {**info, "is_success": success, "record": record})

    def _check_success_key(self) -> None:
        """After a whole episode in which the env never set the card's success key: refuse (a typo
        in env_success would otherwise judge every episode a failure, silently)."""
        if self._episode_done and self.success_from != RETURN_SUCCESS and not self._key_seen:
            keys = ", ".join(k for k in getattr(self, "_last_info_keys", ()) if k != "record") or "none"
            raise EnvProblem(f"env {self.env_id!r} set no info[{self.success_from!r}] in a whole episode "
                             f"(its info keys: {keys}): the card's env_success must name the key the env "
                             f"reports success in, or be 'return'")

    def safety_context(self):
        return None

    def protective_stop(self, reason: str) -> None:  # no arm, no stop: Π_C never raises one here
        pass
