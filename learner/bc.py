"""Behaviour cloning: the approved baseline that RL must beat.

Fits the policy's mean (through tanh) to demo actions with MSE on a held-out split;
saves a policy file with a manifest: data hash, config and metrics.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from hil.policy import PolicyNet, save_policy
from hil.learner.demos import data_hash, demo_files, load_demo_transitions

__all__ = ["BCConfig", "bc_split", "fit_bc", "train_bc"]


@dataclass(frozen=True)
class BCConfig:
    hidden: tuple[int, ...] = (128, 128)
    epochs: int = 60
    batch_size: int = 256
    lr: float = 1e-3
    val_fraction: float = 0.1
    seed: int = 0


def bc_split(n: int, cfg: BCConfig) -> tuple[np.ndarray, np.ndarray]:
    """(train rows, held-out rows) of a seeded split: `fit_bc`'s own, for a learner that must share it."""
    idx = np.random.default_rng(cfg.seed).permutation(n)
    n_val = max(1, int(n * cfg.val_fraction))
    return idx[n_val:], idx[:n_val]


def fit_bc(obs: np.ndarray, act: np.ndarray, cfg: BCConfig = BCConfig(), progress=None,
           split: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[PolicyNet, dict]:
    """Fit a policy's mean to (N, D) observations and (N, A) actions in [-1, 1] (MSE through tanh);
    `split` = (train rows, held-out rows) to share a split with another learner, else a seeded one."""
    act = np.clip(act, -0.999, 0.999)
    n = len(obs)
    if n < 10:
        raise ValueError(f"only {n} transitions to clone: record more demos")
    rng = np.random.default_rng(cfg.seed)
    torch.manual_seed(cfg.seed)
    own = rng.permutation(n)  # drawn either way, so a shared bc_split gives the very same fit
    n_val = max(1, int(n * cfg.val_fraction))
    train, val = (np.asarray(rows, np.int64) for rows in (split or (own[n_val:], own[:n_val])))
    net = PolicyNet(obs.shape[1], act.shape[1], cfg.hidden)
    net.set_normalization(obs[train].mean(0), obs[train].std(0) + 1e-3)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    o, a = torch.from_numpy(np.asarray(obs, np.float32)), torch.from_numpy(np.asarray(act, np.float32))
    t0 = time.perf_counter()

    def loss_on(rows: np.ndarray) -> torch.Tensor:
        mu, _ = net(o[rows])
        return ((torch.tanh(mu) - a[rows]) ** 2).mean()

    for epoch in range(cfg.epochs):
        net.train()
        order = rng.permutation(train)
        for start in range(0, len(order), cfg.batch_size):
            loss = loss_on(order[start : start + cfg.batch_size])
            opt.zero_grad()
            loss.backward()
            opt.step()
        if progress:
            with torch.no_grad():
                progress(epoch + 1, cfg.epochs, float(loss_on(val)))
    net.eval()
    with torch.no_grad():
        metrics = {"train_mse": float(loss_on(train)), "val_mse": float(loss_on(val)), "transitions": n,
                   "train_seconds": time.perf_counter() - t0}
    return net, metrics


def train_bc(demos: str | Path, out: str | Path, cfg: BCConfig = BCConfig(), progress=None) -> dict:
    files = demo_files(demos)
    data = load_demo_transitions(files, mode="policy")
    net, metrics = fit_bc(data["obs"], data["action"], cfg, progress)
    metrics["episodes"] = len(files)
    manifest = {"kind": "bc", "mode": "policy", "data_hash": data_hash(files), "demos": str(demos),
                "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in cfg.__dict__.items()},
                "metrics": metrics}
    save_policy(Path(out), net, 0, manifest)
    return manifest
