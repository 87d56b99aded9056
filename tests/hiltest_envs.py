"""Envs a user would bring, registered on import: `actor.env_id = "hiltest_envs:hiltest/ReachDict-v0"`
makes gym import this module in every process of a block (the tests put tests/ on PYTHONPATH).

ReachDict-v0 has the shape of LeRobot's HIL-SERL envs: a nested Dict observation with the agent's
numbers beside camera pixels (with `image_obs=True`), success in `info["succeed"]`, and
constructor kwargs that change the task."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

__all__ = ["ReachDictEnv", "BrokenStepEnv", "BrokenOnMoveEnv"]


class ReachDictEnv(gym.Env):
    """2-D reach to the origin in 20 steps. Reward −|x| ("dense") or success only ("sparse");
    `image_obs` adds a 32×32 RGB "pixels/front" view (a dot where the agent is)."""

    metadata = {"render_modes": []}

    def __init__(self, image_obs: bool = False, reward_type: str = "dense", radius: float = 0.1) -> None:
        if reward_type not in ("dense", "sparse"):
            raise ValueError(f"reward_type must be dense or sparse, got {reward_type!r}")
        self.image_obs, self.reward_type, self.radius = image_obs, reward_type, radius
        spaces = {"agent_pos": gym.spaces.Box(-2.0, 2.0, (2,), np.float32),
                  "clock": gym.spaces.Box(0.0, 1.0, (1,), np.float32)}
        if image_obs:
            spaces["pixels"] = gym.spaces.Dict({"front": gym.spaces.Box(0, 255, (32, 32, 3), np.uint8)})
        self.observation_space = gym.spaces.Dict(spaces)
        self.action_space = gym.spaces.Box(-0.3, 0.3, (2,), np.float32)

    def _obs(self):
        obs = {"agent_pos": self.x.astype(np.float32), "clock": np.array([self.t / 20], np.float32)}
        if self.image_obs:
            img = np.zeros((32, 32, 3), np.uint8)
            i, j = (np.clip((self.x + 2) / 4 * 31, 0, 31)).astype(int)
            img[i, j] = (255, 255, 255)
            obs["pixels"] = {"front": img}
        return obs

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.t = self.np_random.uniform(-1, 1, 2), 0
        return self._obs(), {}

    def step(self, action):
        self.x = np.clip(self.x + np.asarray(action, float), -2, 2)
        self.t += 1
        dist = float(np.linalg.norm(self.x))
        succeed = dist < self.radius
        reward = float(succeed) if self.reward_type == "sparse" else -dist
        return self._obs(), reward, succeed, self.t >= 20, {"succeed": succeed}


class BrokenStepEnv(ReachDictEnv):
    """Fails in its first step, as gym-hil's envs do under MuJoCo 4 (`data.qM` is gone)."""

    def step(self, action):
        raise AttributeError("'mujoco._structs.MjData' object has no attribute 'qM'")


class BrokenOnMoveEnv(ReachDictEnv):
    """Steps while the action is zero (the baseline's evaluation passes), fails once it moves (in
    an actor, with its exploration)."""

    def step(self, action):
        if np.any(np.asarray(action) != 0):
            raise RuntimeError("the contact solver diverged\n(a second line nobody needs)")
        return super().step(action)


gym.register("hiltest/BrokenOnMove-v0", entry_point=BrokenOnMoveEnv)
gym.register("hiltest/ReachDict-v0", entry_point=ReachDictEnv)
gym.register("hiltest/BrokenStep-v0", entry_point=BrokenStepEnv)
