"""The policy network shared by actors (inference), the learner (SAC actor) and BC.

A tanh-squashed Gaussian MLP: normalized observation (B, D) → action (B, A) in
[-1, 1]. BC trains its mean; SAC samples it. Weights travel as float32 safetensors
with the architecture in JSON (`CheckpointMessage`), and live on disk as
`.safetensors` files written atomically (write, fsync, rename).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import safetensors.numpy as stnp
import torch
from torch import nn

from hil import ENV_ID
from hil.camera_heads import CameraHeads, CameraLayout
from hil.codec import CodecError, safetensors_metadata
from hil.messages import CheckpointMessage

__all__ = ["PolicyNet", "one_torch_thread", "policy_from_message", "save_policy", "load_policy", "atomic_write_bytes",
           "policy_obs_dim", "policy_dims", "make_stock_env", "LOG_STD_MIN", "LOG_STD_MAX"]

LOG_STD_MIN, LOG_STD_MAX = -5.0, 1.0
RESIDUAL_EXTRA = 8  # residual policies also see the base action (4) and the skill phase (one-hot 4)


def policy_obs_dim(state_dim: int, mode: str, episode_clock: bool = False) -> int:
    """Size of what the policy sees: the env state, plus base action and phase in residual mode,
    plus the episode clock (1) when asked."""
    return state_dim + (RESIDUAL_EXTRA if mode == "residual" else 0) + int(episode_clock)


def make_stock_env(env_id: str, env_kwargs: dict | None = None):
    """`gym.make(env_id, **env_kwargs)` for a stock env; any failure there is one ValueError line
    naming the env (an unknown id, a missing extra, a kwarg the env does not take, its own error)."""
    import gymnasium as gym

    try:
        return gym.make(env_id, **dict(env_kwargs or {}))
    except Exception as exc:  # noqa: BLE001 - the user's env and its constructor: any exception is theirs
        first = (str(exc).strip().splitlines() or [""])[0]
        kwargs = f" with env_kwargs {dict(env_kwargs)}" if env_kwargs else ""
        raise ValueError(f"actor.env_id {env_id!r}{kwargs}: gym.make raised {type(exc).__name__}: {first} "
                         f"(the env failed, not hil)") from None


def policy_dims(mode: str, env_id: str = ENV_ID, episode_clock: bool = False,
                env_kwargs: dict | None = None) -> tuple[int, int]:
    """(policy observation size, action size) for an actor mode on an env; a stock env's
    observation size is its state's (`hil.env_spaces`: images are not flattened into it)."""
    if env_id != ENV_ID:
        if episode_clock:
            raise ValueError(f"actor.episode_clock needs the insertion cell's horizon, not env {env_id!r}")
        from hil.env_spaces import split_observation_space

        env = make_stock_env(env_id, env_kwargs)
        try:
            return split_observation_space(env.observation_space).state_dim, int(np.prod(env.action_space.shape))
        finally:
            env.close()
    from hil.cell.env import STATE_DIM

    return policy_obs_dim(STATE_DIM, mode, episode_clock), 4


@contextmanager
def one_torch_thread():
    """Rollouts in this process with one torch thread, then the count it had: a policy acts on one
    observation at a time, and intra-op threads only queue behind other processes on a busy host
    (an ACT base's step went from 1 ms to a 490 ms p99 at two threads beside a block)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


class PolicyNet(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...] = (128, 128),
                 init_log_std: float = 0.0, camera_layout: CameraLayout | None = None) -> None:
        """`camera_layout`: the observation ends in image features, and each camera's go through
        a learned head (`hil.camera_heads`) before the MLP."""
        super().__init__()
        if camera_layout is not None and camera_layout.in_dim != obs_dim:
            raise ValueError(f"camera layout {camera_layout} reads {camera_layout.in_dim} floats, not {obs_dim}")
        self.camera_heads = CameraHeads(camera_layout) if camera_layout is not None else None
        layers: list[nn.Module] = []
        last = obs_dim if camera_layout is None else camera_layout.out_dim
        for h in hidden:
            layers += [nn.Linear(last, h), nn.ReLU()]
            last = h
        self.trunk = nn.Sequential(*layers)
        self.mean = nn.Linear(last, act_dim)
        self.log_std = nn.Linear(last, act_dim)
        with torch.no_grad():  # start near a zero action: a fresh residual policy is residual-zero
            self.mean.weight.mul_(0.01)
            self.mean.bias.zero_()
            self.log_std.weight.mul_(0.01)
            self.log_std.bias.fill_(init_log_std)  # exploration noise starts at this scale
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))
        self.obs_dim, self.act_dim, self.hidden = obs_dim, act_dim, tuple(hidden)
        self.encoder_sha256 = ""  # the frozen image encoder whose features it reads (hil.vision); "" = none

    def set_normalization(self, mean: np.ndarray, std: np.ndarray) -> None:
        self.obs_mean.copy_(torch.as_tensor(mean, dtype=torch.float32))
        self.obs_std.copy_(torch.as_tensor(np.maximum(std, 1e-6), dtype=torch.float32))

    def normalize(self, obs: torch.Tensor) -> torch.Tensor:
        return ((obs - self.obs_mean) / self.obs_std).clamp(-10.0, 10.0)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, D) raw observations → pre-tanh mean and log-std, each (B, A)."""
        z = self.normalize(obs)
        z = self.trunk(z if self.camera_heads is None else self.camera_heads(z))
        return self.mean(z), self.log_std(z).clamp(LOG_STD_MIN, LOG_STD_MAX)

    def sample(self, obs: torch.Tensor, noise: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterized tanh-Gaussian sample (B, A) and its log-probability (B,); `noise`
        (B, A) standard normal, drawn here when not given."""
        mu, log_std = self(obs)
        std = log_std.exp()
        u = mu + std * (torch.randn_like(mu) if noise is None else noise)
        a = torch.tanh(u)
        logp = (-0.5 * ((u - mu) / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        logp = logp - (2 * (math.log(2) - u - nn.functional.softplus(-2 * u))).sum(-1)
        return a, logp

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool = True, generator: torch.Generator | None = None) -> np.ndarray:
        """One observation (D,) → action (A,) float32 in [-1, 1]. The deterministic action of a
        state policy runs in numpy on a snapshot of the weights (~0.02 ms against ~0.13 ms for
        torch's per-call overhead; evaluations call it at every step), taken again whenever a
        weight or buffer changed (in place or replaced)."""
        if deterministic and self.camera_heads is None:
            return self._mean_action(obs)
        mu, log_std = self(torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0))
        if deterministic:
            return torch.tanh(mu)[0].numpy().astype(np.float32)
        noise = torch.randn(mu.shape, generator=generator)
        return torch.tanh(mu + log_std.exp() * noise)[0].numpy().astype(np.float32)

    def _mean_action(self, obs: np.ndarray) -> np.ndarray:
        tensors = (self.obs_mean, self.obs_std, *self.trunk.parameters(), self.mean.weight, self.mean.bias)
        key = tuple((t.data_ptr(), t._version) for t in tensors)
        snap = self.__dict__.get("_numpy_snapshot")
        if snap is None or snap[0] != key:
            f32 = lambda t: np.ascontiguousarray(t.detach().cpu().numpy(), np.float32)  # noqa: E731
            linears = [m for m in self.trunk if isinstance(m, nn.Linear)]
            snap = (key, f32(self.obs_mean), f32(self.obs_std), [(f32(m.weight.T), f32(m.bias)) for m in linears],
                    (f32(self.mean.weight.T), f32(self.mean.bias)))
            self.__dict__["_numpy_snapshot"] = snap
        _, mean, std, layers, (w, b) = snap
        z = np.asarray(obs, np.float32)
        if z.shape != mean.shape:
            raise ValueError(f"observation of shape {z.shape}, the policy reads {mean.shape}")
        z = np.clip((z - mean) / std, -10.0, 10.0)
        for lw, lb in layers:
            z = np.maximum(z @ lw + lb, 0.0)
        return np.tanh(z @ w + b).astype(np.float32, copy=False)

    def architecture(self) -> dict[str, Any]:
        arch = {"kind": "tanh_gaussian_mlp", "obs_dim": self.obs_dim, "act_dim": self.act_dim,
                "hidden": list(self.hidden)}
        if self.encoder_sha256:
            arch["encoder_sha256"] = self.encoder_sha256
        if self.camera_heads is not None:
            arch["camera_heads"] = self.camera_heads.layout.to_dict()
        return arch

    def weights(self) -> dict[str, np.ndarray]:
        return {k: v.detach().cpu().numpy().astype(np.float32) for k, v in self.state_dict().items()}


def _build(architecture: dict[str, Any], weights: dict[str, np.ndarray]) -> PolicyNet:
    try:
        if architecture.get("kind") != "tanh_gaussian_mlp":
            raise ValueError(f"unknown policy kind {architecture.get('kind')!r}")
        hidden = tuple(int(h) for h in architecture["hidden"])
        if not hidden or any(h <= 0 or h > 4096 for h in hidden) or len(hidden) > 8:
            raise ValueError(f"implausible hidden sizes {hidden}")
        heads = architecture.get("camera_heads")
        layout = CameraLayout.from_dict(heads) if heads is not None else None
        with torch.device("meta"):  # no random init to throw away: 7 of the 9 ms a 3 MB swap cost
            net = PolicyNet(int(architecture["obs_dim"]), int(architecture["act_dim"]), hidden, camera_layout=layout)
        net.load_state_dict({k: torch.from_numpy(np.array(v, np.float32)) for k, v in weights.items()}, strict=True,
                            assign=True)
        net.encoder_sha256 = str(architecture.get("encoder_sha256", ""))
    except (KeyError, ValueError, TypeError, RuntimeError) as exc:
        raise CodecError("architecture", str(exc)) from None
    net.eval()
    return net


def policy_from_message(msg: CheckpointMessage, obs_dim: int, act_dim: int) -> PolicyNet:
    """Build a policy from a checkpoint message; shapes must match what this actor feeds it."""
    net = _build(msg.architecture, msg.weights)
    if (net.obs_dim, net.act_dim) != (obs_dim, act_dim):
        raise CodecError("architecture", f"policy is {net.obs_dim}→{net.act_dim}, actor needs {obs_dim}→{act_dim}")
    return net


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write, fsync, rename, fsync the folder: a reader sees the old file or the whole new one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def save_policy(path: Path, net: PolicyNet, version: int, manifest: dict[str, Any]) -> None:
    """A policy file: weights + {"version", "architecture", "manifest"} as safetensors metadata."""
    meta = {"version": str(version), "architecture": json.dumps(net.architecture()), "manifest": json.dumps(manifest)}
    atomic_write_bytes(Path(path), stnp.save(net.weights(), metadata=meta))


def load_policy(path: Path) -> tuple[PolicyNet, int, dict[str, Any]]:
    """Load a policy file written by `save_policy` → (net, version, manifest)."""
    data = Path(path).read_bytes()
    try:
        weights = stnp.load(data)
        meta = safetensors_metadata(data)
        arch = json.loads(meta["architecture"])
        version = int(meta["version"])
        manifest = json.loads(meta.get("manifest", "{}"))
    except Exception as exc:
        raise CodecError("malformed", f"{path}: not a hil policy file ({exc})") from None
    return _build(arch, weights), version, manifest
