"""Learner throughput: RLPD critic updates per second, as ratios taken in one run.

1. The default block's learner sizes (`hil/configs/block.toml`: UTD 4, batch 256, ensemble 4,
   128×128, LayerNorm): this version eager with MKL's products (torch's) and with OpenBLAS's
   (numpy's, `learner.gemm`), and as the block configures it (`gemm = "auto"` picks the faster,
   `compile` keeps inductor only where it measures faster), against the learner of an earlier
   revision (`--baseline-rev`, loaded from git), on 1 and 2 torch threads.
2. Equal work beside a peer: Stable-Baselines3 SAC's gradient steps/s against this learner
   with the same batch and hidden sizes, 2 critics, no LayerNorm and one actor update per
   critic update (SB3's `train` step), on the same threads (`pip install -e ".[bench]"`).

3. The floor: the matmul FLOPs of one critic update (the actor's update amortized over the UTD)
   divided by this host's measured batched-matmul throughput at the critic's own shapes (the
   better of MKL and OpenBLAS); each
   rate is also printed as a fraction of that floor, so anyone can see how much is left.

Rounds alternate the variants and keep each one's best: the machine is shared and noisy.

Print the host (`lscpu`'s model and vector flags) beside the figures: they differ by host.

    python bench/learner.py [--seconds 3] [--rounds 3] [--threads 1,2] [--baseline-rev 3af0481]
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import hil  # noqa: F401
import numpy as np
import torch

from hil.config import LearnerConfig, load_config
from hil.learner.gemm import BACKENDS, limit_openblas_threads
from hil.learner.replay import ReplayStore
from hil.learner.rlpd import RLPDAgent

from _host import host_line

ROOT = Path(__file__).resolve().parent.parent
OBS, ACT = 33, 4


def _store(n: int = 5000) -> ReplayStore:
    rng = np.random.default_rng(0)
    store = ReplayStore(OBS, ACT, 10_000)
    for buf in (store.online, store.demo):
        buf.add(obs=rng.normal(size=(n, OBS)).astype(np.float32), action=rng.uniform(-1, 1, (n, ACT)).astype(np.float32),
                reward=rng.normal(size=n).astype(np.float32), next_obs=rng.normal(size=(n, OBS)).astype(np.float32),
                terminated=np.zeros(n, np.float32))
    return store


def _baseline_agent_class(rev: str):
    """RLPDAgent as revision `rev` wrote it (learner/rlpd.py from git), on today's config."""
    source = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:learner/rlpd.py"], check=True,
                            capture_output=True, text=True).stdout
    path = Path(tempfile.mkdtemp()) / "rlpd_baseline.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("rlpd_baseline", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.RLPDAgent


class HilRunner:
    def __init__(self, agent_cls, cfg: LearnerConfig, store: ReplayStore) -> None:
        self.agent, self.cfg = agent_cls(OBS, ACT, cfg), cfg
        rng = np.random.default_rng(1)
        self.sample = lambda: store.sample(cfg.batch_size, cfg.demo_ratio, rng, cfg.n_step, cfg.gamma)  # noqa: E731
        t0 = time.perf_counter()
        for _ in range(3):
            self.agent.update(self.sample)  # warm-up (and compilation)
        self.setup_s = time.perf_counter() - t0

    def rate(self, seconds: float) -> float:
        t0, before = time.perf_counter(), self.agent.critic_updates
        while time.perf_counter() - t0 < seconds:
            self.agent.update(self.sample)
        return (self.agent.critic_updates - before) / (time.perf_counter() - t0)


class Sb3Runner:
    """SB3 SAC's `train()` on a full replay buffer of random transitions."""

    def __init__(self, batch: int, hidden: tuple[int, ...]) -> None:
        import gymnasium as gym
        from stable_baselines3 import SAC
        from stable_baselines3.common.logger import configure

        class Spaces(gym.Env):
            observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS,), np.float32)
            action_space = gym.spaces.Box(-1.0, 1.0, (ACT,), np.float32)

            def reset(self, *, seed=None, options=None):
                return np.zeros(OBS, np.float32), {}

            def step(self, action):
                return np.zeros(OBS, np.float32), 0.0, False, False, {}

        self.model = SAC("MlpPolicy", Spaces(), batch_size=batch, buffer_size=10_000, learning_starts=0,
                         policy_kwargs={"net_arch": list(hidden)}, device="cpu", seed=0)
        self.model.set_logger(configure(None, []))
        rb, n, rng = self.model.replay_buffer, 5000, np.random.default_rng(0)
        rb.observations[:n, 0] = rng.normal(size=(n, OBS))
        rb.next_observations[:n, 0] = rng.normal(size=(n, OBS))
        rb.actions[:n, 0] = rng.uniform(-1, 1, (n, ACT))
        rb.rewards[:n, 0] = rng.normal(size=n)
        rb.pos = n
        self.model.train(gradient_steps=5, batch_size=batch)
        self.setup_s = 0.0

    def rate(self, seconds: float) -> float:
        steps, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            self.model.train(gradient_steps=20, batch_size=self.model.batch_size)
            steps += 20
        return steps / (time.perf_counter() - t0)


def update_flops(cfg: LearnerConfig, obs: int = OBS, act: int = ACT) -> float:
    """Matmul FLOPs of one critic update plus 1/UTD of an actor update (backward = 2 × forward)."""
    def mlp(sizes):  # forward FLOPs per sample
        return 2 * sum(a * b for a, b in zip(sizes[:-1], sizes[1:]))

    q = mlp([obs + act, *cfg.hidden, 1])
    pi = mlp([obs, *cfg.hidden, 2 * act])
    critic = cfg.subset * q + pi + 3 * cfg.ensemble * q  # target subset, next action, critic fwd + bwd
    actor = 3 * pi + 3 * cfg.ensemble * q  # actor fwd + bwd, critic fwd + bwd to the action
    return cfg.batch_size * (critic + actor / cfg.utd)


def matmul_gflops(cfg: LearnerConfig, seconds: float = 0.5, rounds: int = 3) -> float:
    """This host's batched-matmul throughput (GFLOP/s) at the critic's hidden-layer shape
    (E, B, H) × (E, H, H): the best of MKL (torch) and OpenBLAS (numpy), alternating."""
    h = cfg.hidden[-1]
    x, w, b = torch.randn(cfg.ensemble, cfg.batch_size, h), torch.randn(cfg.ensemble, h, h), torch.randn(cfg.ensemble, 1, h)
    best = 0.0
    for _ in range(rounds):
        for fn in BACKENDS.values():
            for _ in range(20):
                fn(b, x, w)
            n, t0 = 0, time.perf_counter()
            while time.perf_counter() - t0 < seconds:
                for _ in range(50):
                    fn(b, x, w)
                n += 50
            best = max(best, n * 2 * cfg.ensemble * cfg.batch_size * h * h / (time.perf_counter() - t0) / 1e9)
    return best


def _mode(agent: RLPDAgent) -> str:
    """How the configured learner chose to run: its products and whether its losses compiled."""
    compiled = agent.critic_loss.active and agent.actor_loss.active
    timed = ", ".join(f"{k} {v:.2f} ms" for k, v in agent.gemm.timings_ms.items())
    return f"{agent.gemm.name} products ({timed or 'as set'}), {'compiled' if compiled else 'eager'}"


def _best(runners: dict, seconds: float, rounds: int) -> dict[str, float]:
    best = {k: 0.0 for k in runners}
    for _ in range(rounds):
        for name, r in runners.items():
            best[name] = max(best[name], r.rate(seconds))
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=3.0, help="per variant and round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", default="1,2", help="comma-separated torch thread counts")
    ap.add_argument("--baseline-rev", default="3af0481", help="git revision whose learner/rlpd.py is 'before'")
    ap.add_argument("--no-peer", action="store_true", help="skip Stable-Baselines3")
    args = ap.parse_args()
    # The compile probe's decisions go to a folder of this run: the bench measures "as configured"
    # afresh each time, and its probe (first calls beside other variants) must not decide for the
    # user's blocks (learner.compiled remembers a "slower" per host in $HIL_DATA_DIR).
    os.environ["HIL_DATA_DIR"] = tempfile.mkdtemp(prefix="hil-bench-learner-")
    print(host_line(), flush=True)
    block = load_config(ROOT / "hil" / "configs" / "block.toml").learner
    store = _store()
    before = _baseline_agent_class(args.baseline_rev)
    equal = replace(block, ensemble=2, subset=2, layer_norm=False, utd=1, policy_ema=0.0, demo_ratio=0.0)
    for threads in (int(t) for t in args.threads.split(",")):
        torch.set_num_threads(threads)
        limit_openblas_threads(threads)
        runners = {f"before ({args.baseline_rev})": HilRunner(before, replace(block, compile=False), store),
                   "eager, MKL products": HilRunner(RLPDAgent, replace(block, compile=False, gemm="torch"), store),
                   "eager, OpenBLAS products": HilRunner(RLPDAgent, replace(block, compile=False, gemm="openblas"),
                                                         store),
                   "as configured": HilRunner(RLPDAgent, block, store)}
        best = _best(runners, args.seconds, args.rounds)
        ref = best[f"before ({args.baseline_rev})"]
        gflops = matmul_gflops(block)
        floor = gflops * 1e9 / update_flops(block)
        print(f"threads={threads} default block sizes (UTD {block.utd}, batch {block.batch_size}, E={block.ensemble}, "
              f"hidden {list(block.hidden)}, LayerNorm): " + ", ".join(
                  f"{k} {v:.0f}/s ({v / ref:.2f}×, {v / floor:.0%} of the floor)" for k, v in best.items())
              + f"; floor {floor:.0f} updates/s ({update_flops(block) / 1e6:.1f} MFLOP per update at {gflops:.0f} "
                f"GFLOP/s measured); as configured: {_mode(runners['as configured'].agent)}, set-up "
                f"{runners['as configured'].setup_s:.0f} s", flush=True)
        if args.no_peer:
            continue
        try:
            peer = {"SB3 SAC": Sb3Runner(equal.batch_size, equal.hidden)}
        except ImportError:
            print("  (Stable-Baselines3 is not installed: pip install -e '.[bench]')", file=sys.stderr)
            continue
        peer |= {"hil eager, MKL products": HilRunner(RLPDAgent, replace(equal, compile=False, gemm="torch"), store),
                 "hil as configured": HilRunner(RLPDAgent, equal, store)}
        best = _best(peer, args.seconds, args.rounds)
        sb3 = best["SB3 SAC"]
        floor = matmul_gflops(equal) * 1e9 / update_flops(equal)
        print(f"threads={threads} equal work (2 critics, no LayerNorm, batch {equal.batch_size}, hidden "
              f"{list(equal.hidden)}, one actor update per critic update): " + ", ".join(
                  f"{k} {v:.0f} gradient steps/s ({v / sb3:.2f}× SB3, {v / floor:.0%} of the floor)"
                  for k, v in best.items()) + f"; floor {floor:.0f}/s; as configured: "
                f"{_mode(peer['hil as configured'].agent)}", flush=True)


if __name__ == "__main__":
    main()
