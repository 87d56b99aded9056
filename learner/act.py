"""Training an ACT-style chunk policy (`hil.chunking`) on demo episodes.

Each demo step i becomes one sample: the state at i (25,) and the next K sent actions
(K, 4), the entries past the episode's end masked out of the loss (ACT's is_pad). The loss
is L1, as ACT's. A held-out split of whole episodes gives the validation L1. The policy file's
manifest names the demos (folder and data hash), the config, the chunk size, the execution
and the action semantics the demos were recorded with (frame, scales, control rate), and the
observation layout, so a block can refuse a checkpoint that does not fit its cell.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from hil.chunking import ChunkExecution, ChunkPolicyNet, load_chunk_policy, save_chunk_policy
from hil.learner.demos import data_hash, demo_files
from hil.records import read_episode
from hil.rewards.classifier import file_sha256

from hil.cell.layout import FIXTURE_ESTIMATE, state_slice

_TCP_XY = slice(state_slice("tcp_pos").start, state_slice("tcp_pos").start + 2)
_ESTIMATE_XY = slice(FIXTURE_ESTIMATE.start, FIXTURE_ESTIMATE.start + 2)

__all__ = ["ACTConfig", "chunk_samples", "fit_act", "train_act", "action_semantics", "obs_layout"]


@dataclass(frozen=True)
class ACTConfig:
    chunk: int = 5  # K actions per prediction (0.5 s at 10 Hz): K = 10 and 20 imitated the skill worse (NOTES)
    horizon: int = 1  # execution: steps per chunk before re-planning (1 = every step)
    ensemble: bool = False  # True: average the overlapping chunks (ACT's temporal ensembling)
    ensemble_m: float = 0.1
    d_model: int = 64
    layers: int = 2
    heads: int = 4
    dropout: float = 0.0  # training only
    symlog: float = 3.0  # the policy's input compression (hil.chunking.ChunkPolicyNet); 0 = linear
    obs_noise: float = 0.0  # training only: Gaussian noise on the normalized observation (std)
    # Training only: the whole scene (TCP and fixture estimate) moved by a uniform planar shift of
    # up to this many metres. World-frame actions do not change under it, so the policy learns
    # to act on where the TCP is relative to the fixture, not on where the episode happened to start.
    shift_m: float = 0.03
    epochs: int = 150
    batch_size: int = 128
    lr: float = 1e-3
    val_fraction: float = 0.1
    seed: int = 0

    def __post_init__(self) -> None:
        ChunkExecution(self.chunk, self.horizon, self.ensemble, self.ensemble_m)  # refuses bad sizes at load
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError("epochs and batch_size must be ≥ 1")

    def execution(self) -> ChunkExecution:
        return ChunkExecution(self.chunk, self.horizon, self.ensemble, self.ensemble_m)


def obs_layout() -> list[list]:
    """The cell's state layout as [name, size] pairs: what a chunk policy was trained to read."""
    from hil.cell.layout import STATE_LAYOUT

    return [[name, n] for name, n in STATE_LAYOUT]


def action_semantics(cell) -> dict:
    """What one normalized action meant where the demos were recorded (a `CellConfig`)."""
    return {"frame": "world", "scale_pos_m": cell.action.scale_pos_m, "scale_yaw_rad": cell.action.scale_yaw_rad,
            "control_hz": cell.control_hz}


def chunk_samples(files: list[Path], chunk: int, keep=None) -> dict[str, np.ndarray]:
    """obs (N, D), target (N, K, A), mask (N, K) bool and episode (N,) of demo files; `keep(step)`
    picks the steps that start a sample (the operator's, for corrections); with `keep`, none kept gives
    empty arrays."""
    obs, target, mask, episode = [], [], [], []
    for e, f in enumerate(files):
        steps, _ = read_episode(f)
        sent = np.asarray([s["sent"] for s in steps], np.float32)
        for i, s in enumerate(steps):
            if keep is not None and not keep(s):
                continue
            ahead = sent[i:i + chunk]
            pad = chunk - len(ahead)
            obs.append(np.asarray(s["obs"], np.float32))
            target.append(np.concatenate([ahead, np.repeat(ahead[-1:], pad, 0)]) if pad else ahead)
            mask.append(np.arange(chunk) < len(ahead))
            episode.append(e)
    if not obs:
        if keep is None:
            raise ValueError("no demo steps to learn chunks from")
        return {"obs": np.zeros((0, 0), np.float32), "target": np.zeros((0, chunk, 0), np.float32),
                "mask": np.zeros((0, chunk), bool), "episode": np.zeros(0, np.int64)}  # nothing kept
    return {"obs": np.stack(obs), "target": np.stack(target), "mask": np.stack(mask),
            "episode": np.asarray(episode, np.int64)}


def fit_act(data: dict[str, np.ndarray], cfg: ACTConfig, init: ChunkPolicyNet | None = None,
            progress=None) -> tuple[ChunkPolicyNet, dict]:
    """L1 on the unmasked chunk entries; a held-out split of whole episodes. `init` fine-tunes
    an existing policy (its normalization kept); otherwise a fresh net normalized on the data."""
    rng = np.random.default_rng(cfg.seed)
    torch.manual_seed(cfg.seed)
    episodes = np.unique(data["episode"])
    n_val = max(1, int(round(len(episodes) * cfg.val_fraction))) if len(episodes) > 1 else 0
    val_eps = rng.permutation(episodes)[:n_val]
    is_val = np.isin(data["episode"], val_eps)
    train, val = np.flatnonzero(~is_val), np.flatnonzero(is_val)
    o, y, m = (torch.from_numpy(data[k]) for k in ("obs", "target", "mask"))
    if init is None:
        net = ChunkPolicyNet(o.shape[1], y.shape[2], cfg.chunk, cfg.d_model, cfg.layers, cfg.heads, dropout=cfg.dropout,
                             symlog=cfg.symlog)
        net.set_normalization(data["obs"][train].mean(0), data["obs"][train].std(0) + 1e-3)
    else:
        net = init
        if (net.obs_dim, net.act_dim, net.chunk) != (o.shape[1], y.shape[2], cfg.chunk):
            raise ValueError(f"the initial policy is {net.obs_dim}→{net.chunk}×{net.act_dim}, "
                             f"the data {o.shape[1]}→{cfg.chunk}×{y.shape[2]}")
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=1e-4)
    steps_total = cfg.epochs * max(1, -(-len(train) // cfg.batch_size))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, cfg.lr, total_steps=steps_total)

    def l1(rows: np.ndarray, noisy: bool = False) -> torch.Tensor:
        if len(rows) == 0:
            return torch.tensor(float("nan"))
        x = o[rows]
        if noisy and cfg.shift_m > 0:
            shift = (torch.rand(len(rows), 2) * 2 - 1) * cfg.shift_m
            x = x.clone()
            x[:, _TCP_XY] += shift
            x[:, _ESTIMATE_XY] += shift
        if noisy and cfg.obs_noise > 0:
            x = x + cfg.obs_noise * net.obs_std * torch.randn_like(x)
        err = (net(x) - y[rows]).abs().mean(-1)
        return (err * m[rows]).sum() / m[rows].sum()

    t0 = time.perf_counter()
    net.train()
    for epoch in range(cfg.epochs):
        order = rng.permutation(train)
        for start in range(0, len(order), cfg.batch_size):
            loss = l1(order[start:start + cfg.batch_size], noisy=True)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
        if progress and (epoch + 1) % 10 == 0:
            net.eval()
            with torch.no_grad():
                progress(epoch + 1, cfg.epochs, float(l1(val)))
            net.train()
    net.eval()
    with torch.no_grad():
        metrics = {"train_l1": float(l1(train)), "val_l1": float(l1(val)), "samples": int(len(o)),
                   "val_episodes": int(n_val), "train_seconds": round(time.perf_counter() - t0, 2)}
    return net, metrics


def train_act(demos: str | Path, out: str | Path, cfg: ACTConfig, cell, init: str | Path | None = None,
              extra: list[Path] | None = None, progress=None) -> dict:
    """Train (or, from `init`, fine-tune) a chunk policy on the demos under a folder (plus `extra`
    episode files: corrections); write it with its manifest to `out`; return the manifest."""
    files = demo_files(demos)
    extra = list(extra or [])
    init_net = load_chunk_policy(init)[0] if init else None
    data = chunk_samples(files, cfg.chunk)
    n_corr = corrected = 0
    if extra:  # corrections: the operator's steps start samples; their chunks run on past the handback
        more = chunk_samples(extra, cfg.chunk, keep=lambda s: s["authority"] == "operator")
        n_corr, corrected = len(more["obs"]), len(np.unique(more["episode"]))
        if n_corr:
            more["episode"] = more["episode"] + len(files)
            data = {k: np.concatenate([data[k], more[k]]) for k in data}
    net, metrics = fit_act(data, cfg, init_net, progress)
    metrics.update(correction_samples=n_corr, correction_episodes=corrected, episodes=len(files) + corrected)
    demos_named = os.path.relpath(Path(demos).resolve(), Path(out).resolve().parent)  # found from the file's folder
    manifest = {"kind": "act", "mode": "nominal", "data_hash": data_hash(files), "demos": demos_named,
                "extra_episodes": len(extra), "extra_hash": data_hash(extra) if extra else "",
                "config": asdict(cfg), "chunk": cfg.chunk,
                "execution": {"horizon": cfg.horizon, "ensemble": cfg.ensemble, "ensemble_m": cfg.ensemble_m},
                "obs_layout": obs_layout(), "action_semantics": action_semantics(cell),
                "init": {"file": str(init), "sha256": file_sha256(Path(init))} if init else {}, "metrics": metrics}
    save_chunk_policy(Path(out), net, manifest)
    return manifest
