"""Learner throughput at the default config: RLPD critic updates per second, for the default
sizes and a few alternatives (why the defaults are what they are), on one torch thread and
on two (`learner.torch_threads`; two pay off only when the learner has a core to spare,
as beside one actor in `bench/learning.py`).

    python bench/learner.py [--seconds 5] [--threads 1,2]
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import hil  # noqa: F401
import numpy as np
import torch

from hil.config import LearnerConfig
from hil.learner.replay import ReplayStore
from hil.learner.rlpd import RLPDAgent


def rate(cfg: LearnerConfig, seconds: float, obs_dim: int = 33) -> float:
    agent = RLPDAgent(obs_dim, 4, cfg)
    store = ReplayStore(obs_dim, 4, 10_000)
    n = 5000
    store.online.add(obs=np.random.randn(n, obs_dim).astype(np.float32), action=np.random.uniform(-1, 1, (n, 4)).astype(np.float32),
                     reward=np.random.randn(n).astype(np.float32), next_obs=np.random.randn(n, obs_dim).astype(np.float32),
                     terminated=np.zeros(n, np.float32))
    rng = np.random.default_rng(0)
    sample = lambda: store.sample(cfg.batch_size, 0.0, rng)  # noqa: E731
    agent.update(sample)
    t0, before = time.perf_counter(), agent.critic_updates
    while time.perf_counter() - t0 < seconds:
        agent.update(sample)
    return (agent.critic_updates - before) / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--threads", default="1,2", help="comma-separated torch thread counts to measure")
    args = ap.parse_args()
    base = LearnerConfig()
    bench_best = replace(base, batch_size=512, utd=4, policy_ema=0.002)  # bench/learning.py's best variant
    variants = [("default", base),
                ("E=10 (RLPD paper)", replace(base, ensemble=10)),
                ("hidden 256x256", replace(base, hidden=(256, 256))),
                ("batch 256", replace(base, batch_size=256)),
                ("no LayerNorm", replace(base, layer_norm=False)),
                ("batch 512, UTD 4", bench_best)]
    for threads in (int(t) for t in args.threads.split(",")):
        torch.set_num_threads(threads)
        for name, cfg in variants:
            r = rate(cfg, args.seconds)
            print(f"threads={threads} {name:<20} E={cfg.ensemble:<3} hidden={list(cfg.hidden)} batch={cfg.batch_size:<4} "
                  f"{r:7.0f} critic updates/s  (≈ {r / cfg.utd:5.0f} env steps/s at UTD {cfg.utd})", flush=True)


if __name__ == "__main__":
    main()
