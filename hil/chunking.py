"""Action chunking, ACT-style (Zhao et al. 2023): a policy that predicts the next K actions
at once, and the executor that plays its chunks.

`ChunkPolicyNet` maps one normalized observation (B, D) to a chunk (B, K, A) in [-1, 1]:
the observation is projected to a few memory tokens and a small transformer decoder reads
them with K learned queries (no CVAE latent: the demos come from one deterministic skill,
so there is no second mode for a latent to carry; see NOTES "ACT baseline").

`ChunkExecutor` re-plans every `horizon` steps (1 = every step). With temporal ensembling
the action at step t averages every still-running chunk's entry for t, oldest first with
weights exp(−m·i); without it the newest chunk alone acts. A chunk whose inference took
longer than the deadline is rejected: the executor keeps no part of it and reports the step
as stale, so Π_C holds the arm, and asks again at the next step.

Policy files are safetensors with {"architecture", "manifest"} metadata, like MLP policies
(`hil.policy`), with architecture kind "act_chunk".
"""

from __future__ import annotations

import functools
import json
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import safetensors.numpy as stnp
import torch
from torch import nn

from hil.chunk_inference import ChunkInference
from hil.codec import CodecError, safetensors_metadata
from hil.policy import atomic_write_bytes

__all__ = ["ChunkPolicyNet", "ChunkExecution", "ChunkExecutor", "ChunkStep", "save_chunk_policy",
           "load_chunk_policy", "is_chunk_policy", "ensemble_weights", "KIND"]

KIND = "act_chunk"


@dataclass(frozen=True)
class ChunkExecution:
    """How chunks are played: K entries per chunk, a new chunk every `horizon` steps,
    overlapping chunks averaged with weights exp(−m·i) when `ensemble` (i = 0 the oldest)."""

    chunk: int
    horizon: int
    ensemble: bool = False
    ensemble_m: float = 0.1

    def __post_init__(self) -> None:
        if self.chunk < 1 or self.horizon < 1:
            raise ValueError(f"chunk size ({self.chunk}) and execution horizon ({self.horizon}) must be ≥ 1")
        if self.horizon > self.chunk:
            raise ValueError(f"execution horizon {self.horizon} is longer than the chunk ({self.chunk} actions)")
        if self.ensemble_m < 0:
            raise ValueError(f"ensemble_m must be ≥ 0, got {self.ensemble_m}")


class ChunkPolicyNet(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, chunk: int, d_model: int = 64, layers: int = 2,
                 heads: int = 4, memory_tokens: int = 4, dropout: float = 0.0, symlog: float = 0.0) -> None:
        super().__init__()
        # symlog > 0: the normalized input u (in standard deviations) enters as sign(u)·log(1 + |u|·symlog),
        # so a tenth of a millimetre near the hole is as visible as centimetres in the approach.
        self.symlog = float(symlog)
        self.obs_dim, self.act_dim, self.chunk = obs_dim, act_dim, chunk
        self.d_model, self.layers, self.heads, self.memory_tokens = d_model, layers, heads, memory_tokens
        self.encode = nn.Sequential(nn.Linear(obs_dim, 2 * d_model), nn.ReLU(), nn.Dropout(dropout),
                                    nn.Linear(2 * d_model, memory_tokens * d_model))
        self.queries = nn.Parameter(0.02 * torch.randn(chunk, d_model))
        layer = nn.TransformerDecoderLayer(d_model, heads, dim_feedforward=2 * d_model, dropout=dropout,
                                           batch_first=True, norm_first=True)
        self.decoder = nn.TransformerDecoder(layer, layers)
        self.head = nn.Linear(d_model, act_dim)
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))

    def set_normalization(self, mean: np.ndarray, std: np.ndarray) -> None:
        self.obs_mean.copy_(torch.as_tensor(mean, dtype=torch.float32))
        self.obs_std.copy_(torch.as_tensor(np.maximum(std, 1e-6), dtype=torch.float32))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """(B, D) raw observations → (B, K, A) actions in [-1, 1]."""
        z = (obs - self.obs_mean) / self.obs_std
        z = torch.sign(z) * torch.log1p(z.abs() * self.symlog) if self.symlog > 0 else z.clamp(-10.0, 10.0)
        memory = self.encode(z).view(obs.shape[0], self.memory_tokens, self.d_model)
        queries = self.queries.unsqueeze(0).expand(obs.shape[0], -1, -1)
        return torch.tanh(self.head(self.decoder(queries, memory)))

    def train(self, mode: bool = True):
        self._inference = None  # weights may change: the numpy snapshot is rebuilt at the next predict
        return super().train(mode)

    def load_state_dict(self, *args, **kwargs):
        self._inference = None
        return super().load_state_dict(*args, **kwargs)

    def predict(self, obs: np.ndarray) -> np.ndarray:
        """One observation (D,) → its chunk (K, A) float32, through `ChunkInference`, the eval-mode
        net with its constants precomputed, in the compiled kernel or numpy (bench/act.py times
        both against a frozen TorchScript trace and eager torch), the same numbers to 2e-6."""
        if getattr(self, "_inference", None) is None:
            self.eval()
            object.__setattr__(self, "_inference", ChunkInference(self))
        return self._inference(obs)

    def architecture(self) -> dict[str, Any]:
        return {"kind": KIND, "obs_dim": self.obs_dim, "act_dim": self.act_dim, "chunk": self.chunk,
                "d_model": self.d_model, "layers": self.layers, "heads": self.heads,
                "memory_tokens": self.memory_tokens, "symlog": self.symlog}

    def weights(self) -> dict[str, np.ndarray]:
        return {k: v.detach().cpu().numpy().astype(np.float32) for k, v in self.state_dict().items()}


@functools.lru_cache(maxsize=64)  # the executor asks at every step, for one of K counts
def ensemble_weights(n: int, m: float) -> np.ndarray:
    """Normalized weights (n,) of n overlapping chunks' entries, oldest first: exp(−m·i) (read-only)."""
    w = np.exp(-m * np.arange(n, dtype=np.float64))
    w = (w / w.sum()).astype(np.float32)
    w.flags.writeable = False
    return w


@dataclass(frozen=True)
class ChunkStep:
    """One executed step: the action (A,), how many steps old the oldest chunk acting is
    (0 = planned from this very observation), how long this step's inference took (s; 0 when
    no chunk was asked for) and whether this step's chunk came too late and was rejected."""

    action: np.ndarray
    age_steps: int
    latency_s: float
    rejected: bool


class ChunkExecutor:
    """Plays a chunk policy's chunks step by step; `clock` (s) measures each inference."""

    def __init__(self, net: ChunkPolicyNet, execution: ChunkExecution, deadline_s: float,
                 clock: Callable[[], float] = time.perf_counter, scale: np.ndarray | None = None) -> None:
        if execution.chunk != net.chunk:
            raise ValueError(f"execution of {execution.chunk}-action chunks, but the policy predicts {net.chunk}")
        self.net, self.execution, self.deadline_s, self.clock = net, execution, deadline_s, clock
        # (A,) per-component factor from the checkpoint's action semantics into the cell's (None = as is)
        self.scale = None if scale is None else np.asarray(scale, np.float32)
        self.rejected = 0  # chunks that came later than the deadline, over the executor's life
        self.reset()

    def reset(self) -> None:
        self._chunks: deque[tuple[int, np.ndarray]] = deque()  # (step planned at, (K, A))
        self._t = 0
        self._last_plan: int | None = None

    def _due(self) -> bool:
        return self._last_plan is None or self._t - self._last_plan >= self.execution.horizon

    def step(self, obs: np.ndarray) -> ChunkStep:
        """The action for the current step from observation `obs` (D,); advances one step."""
        ex, t, latency, rejected = self.execution, self._t, 0.0, False
        if self._due():
            t0 = self.clock()
            chunk = self.net.predict(obs)
            if self.scale is not None:
                chunk = np.clip(chunk * self.scale, -1.0, 1.0)
            latency = self.clock() - t0
            if latency > self.deadline_s:
                rejected = True
                self.rejected += 1
            else:
                self._chunks.append((t, chunk))
                self._last_plan = t
        while self._chunks and t - self._chunks[0][0] >= ex.chunk:
            self._chunks.popleft()  # every entry of the oldest chunk is in the past
        self._t += 1
        if rejected or not self._chunks:
            # Nothing fresh enough to act on: a zero action that Π_C holds as stale.
            return ChunkStep(np.zeros(self.net.act_dim, np.float32), -1, latency, True)
        live = list(self._chunks) if ex.ensemble else [self._chunks[-1]]
        if len(live) == 1:
            t_plan, c = live[0]
            return ChunkStep(c[t - t_plan].copy(), t - t_plan, latency, False)
        entries = np.stack([c[t - t_plan] for t_plan, c in live])
        action = ensemble_weights(len(live), ex.ensemble_m) @ entries  # (n,) @ (n, A): float32
        return ChunkStep(action, t - live[0][0], latency, False)


def save_chunk_policy(path: Path, net: ChunkPolicyNet, manifest: dict[str, Any]) -> None:
    meta = {"version": "0", "architecture": json.dumps(net.architecture()), "manifest": json.dumps(manifest)}
    atomic_write_bytes(Path(path), stnp.save(net.weights(), metadata=meta))


def _meta(path: Path) -> dict[str, str]:
    try:
        return safetensors_metadata(Path(path).read_bytes())
    except Exception as exc:
        raise CodecError("malformed", f"{path}: not a policy file ({exc})") from None


def is_chunk_policy(path: str | Path) -> bool:
    """True for a policy file whose architecture is a chunk policy (False for MLP policies)."""
    if not path or not Path(path).is_file():
        return False
    try:
        return json.loads(_meta(Path(path)).get("architecture", "{}")).get("kind") == KIND
    except (CodecError, ValueError):
        return False


def load_chunk_policy(path: str | Path) -> tuple[ChunkPolicyNet, dict[str, Any]]:
    """(net, manifest) of a chunk policy file; a file without a manifest is refused."""
    data = Path(path).read_bytes()
    try:
        meta = safetensors_metadata(data)
        arch = json.loads(meta["architecture"])
        manifest = json.loads(meta.get("manifest", "{}"))
        weights = stnp.load(data)
    except Exception as exc:
        raise CodecError("malformed", f"{path}: not a policy file ({exc})") from None
    if arch.get("kind") != KIND:
        raise CodecError("architecture", f"{path}: a {arch.get('kind')!r} policy, not an action-chunking one")
    if not manifest:
        raise CodecError("manifest", f"{path}: no manifest (data hash, chunk size, execution horizon)")
    try:
        dims = {k: int(arch[k]) for k in ("obs_dim", "act_dim", "chunk", "d_model", "layers", "heads", "memory_tokens")}
        if not (0 < dims["chunk"] <= 256 and 0 < dims["d_model"] <= 1024 and 0 < dims["layers"] <= 8):
            raise ValueError(f"implausible sizes {dims}")
        net = ChunkPolicyNet(**dims, symlog=float(arch.get("symlog", 0.0)))
        net.load_state_dict({k: torch.from_numpy(np.array(v, np.float32)) for k, v in weights.items()}, strict=True)
    except (KeyError, ValueError, TypeError, RuntimeError) as exc:
        raise CodecError("architecture", f"{path}: {exc}") from None
    net.eval()
    return net, manifest
