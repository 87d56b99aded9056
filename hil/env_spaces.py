"""How hil reads a stock env's observation: numbers go into one flat "state" vector, images
stay images.

A Dict observation (nested or not, as LeRobot's HIL-SERL envs give: `{"agent_pos": …,
"pixels": {"front": …, "wrist": …}}`) is walked leaf by leaf. A leaf that is an image (a uint8
Box shaped (H, W, 3), (3, H, W), (H, W, 1) or (H, W), both sides ≥ 8 px) becomes a frame under
its path ("pixels/front"), (H, W, 3) uint8: recorded to MCAP with the cell's camera frames and
shown in the live view, never flattened into the state. Every other leaf is flattened, in the
space's own key order, into "state" (float32). A plain Box or Tuple observation is all state.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

__all__ = ["ObservationSplit", "split_observation_space", "MIN_IMAGE_SIDE", "EnvFailure", "EnvProblem", "ENV_FAILED"]

ENV_FAILED = 78  # a block process's exit code when the user's env raised: a restart would fail alike

MIN_IMAGE_SIDE = 8  # px: a smaller uint8 array is a vector of bytes, not a picture


class EnvProblem(ValueError):
    """The user's env cannot run as the card says; no restart of a block process fixes it."""


class EnvFailure(EnvProblem):
    """The user's env raised inside reset or step: not a defect of hil."""

    def __init__(self, env_id: str, where: str, exc: BaseException) -> None:
        first = (str(exc).strip().splitlines() or [""])[0]
        super().__init__(f"env {env_id!r} raised {type(exc).__name__} in its {where}: {first} "
                         "(the env failed, not hil)")


def _is_image(space: gym.Space) -> bool:
    if not isinstance(space, gym.spaces.Box) or space.dtype != np.uint8:
        return False
    shape = space.shape
    if len(shape) == 2:
        return min(shape) >= MIN_IMAGE_SIDE
    if len(shape) == 3 and shape[2] in (1, 3):
        return min(shape[:2]) >= MIN_IMAGE_SIDE
    return len(shape) == 3 and shape[0] in (1, 3) and min(shape[1:]) >= MIN_IMAGE_SIDE


def _leaves(space: gym.Space, path: tuple[str, ...] = ()):
    if isinstance(space, gym.spaces.Dict):
        for key, sub in space.spaces.items():
            yield from _leaves(sub, (*path, str(key)))
    else:
        yield path, space


def _pick(obs, path: tuple[str, ...]):
    for key in path:
        obs = obs[key]
    return obs


def _as_rgb(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 from any of the image layouts `_is_image` accepts."""
    a = np.asarray(image, np.uint8)
    if a.ndim == 2:
        a = a[:, :, None]
    elif a.shape[0] in (1, 3) and a.shape[2] not in (1, 3):  # channels first
        a = np.moveaxis(a, 0, -1)
    return np.ascontiguousarray(np.repeat(a, 3, axis=2) if a.shape[2] == 1 else a)


@dataclass(frozen=True)
class ObservationSplit:
    """Which leaves of an env's observation are state and which are frames.

    `state_leaves`: ((path, space), ...) flattened in this order; `image_leaves`: ((path,
    (H, W)), ...). `state_dim`: the length of "state"."""

    state_leaves: tuple
    image_leaves: tuple
    state_dim: int

    @property
    def image_names(self) -> tuple[str, ...]:
        return tuple("/".join(path) for path, _ in self.image_leaves)

    def observation_space(self) -> gym.spaces.Dict:
        """The adapter's space: "state" (state_dim,) float32 and one (H, W, 3) uint8 Box per image."""
        spaces = {"state": gym.spaces.Box(-np.inf, np.inf, (self.state_dim,), np.float32)}
        for (path, (h, w)) in self.image_leaves:
            spaces["/".join(path)] = gym.spaces.Box(0, 255, (h, w, 3), np.uint8)
        return gym.spaces.Dict(spaces)

    def split(self, obs) -> dict[str, np.ndarray]:
        """{"state": (state_dim,) float32, name: (H, W, 3) uint8 for each image} of one observation."""
        parts = [np.asarray(gym.spaces.flatten(space, _pick(obs, path)), np.float32).ravel()
                 for path, space in self.state_leaves]
        out = {"state": np.concatenate(parts) if parts else np.zeros(0, np.float32)}
        for path, _ in self.image_leaves:
            out["/".join(path)] = _as_rgb(_pick(obs, path))
        return out


def split_observation_space(space: gym.Space) -> ObservationSplit:
    """The split of `space` (see the module's docstring)."""
    state, images = [], []
    for path, leaf in _leaves(space):
        if _is_image(leaf):
            shape = leaf.shape
            hw = shape[:2] if len(shape) == 2 or shape[-1] in (1, 3) else shape[1:]
            images.append((path, (int(hw[0]), int(hw[1]))))
        else:
            state.append((path, leaf))
    dim = sum(int(gym.spaces.flatdim(leaf)) for _, leaf in state)
    return ObservationSplit(tuple(state), tuple(images), dim)
