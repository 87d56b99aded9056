"""The ACT-style baseline's costs and competence, in one run:

- inference per control step (ms): the chunk policy's forward pass on one observation (the
  compiled kernel where the host has a C compiler, numpy, TorchScript, eager torch), and the
  executor's whole step (re-plan + pick the entry), one torch thread, median and p99 over
  `--steps` calls, beside the MLP policy's forward pass as a reference;
- training time (s) on the demos, and the checkpoint's success on nominal against the skill
  that made the demos, on the same evaluation seeds (`--episodes`).

    python bench/act.py [--demos budgets/cards/act/demos] [--episodes 200] [--steps 2000]
    python bench/act.py --checkpoint budgets/cards/act/act-nominal.safetensors   # no training

The goals: ≤ 2 ms per control step; within 0.05 of the skill on nominal from ≤ 50 demos;
≤ 3 min of training.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import hil  # noqa: F401
from hil.actors.build import chunk_execution_of
from hil.actors.evaluate import evaluate
from hil.chunk_inference import ChunkInference
from hil.chunking import ChunkExecutor, load_chunk_policy
from hil.config import load_config
from hil.learner.act import ACTConfig, train_act
from hil.policy import PolicyNet

from _host import host_line


def _timings(fn, steps: int) -> tuple[float, float]:
    for _ in range(50):
        fn()
    t = []
    for _ in range(steps):
        t0 = time.perf_counter()
        fn()
        t.append(time.perf_counter() - t0)
    return float(np.median(t) * 1e3), float(np.percentile(t, 99) * 1e3)


def _torchscript(net, obs: np.ndarray):
    """The executor's previous inference path: a frozen, inference-optimized TorchScript trace."""
    import warnings

    x = torch.as_tensor(obs).unsqueeze(0)
    with warnings.catch_warnings(), torch.inference_mode():
        warnings.simplefilter("ignore")
        return torch.jit.optimize_for_inference(torch.jit.freeze(torch.jit.trace(net.eval(), (x,), check_trace=False)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demos", default="budgets/cards/act/demos")
    ap.add_argument("--checkpoint", default="", help="time and evaluate this file instead of training one")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = load_config()
    print(f"{host_line()}; 1 torch thread")
    from hil.chunk_native import kernel_status, load_kernel

    load_kernel()
    print(f"chunk kernel: {kernel_status()}")
    with tempfile.TemporaryDirectory() as tmp:
        path = args.checkpoint
        if not path:
            path = str(Path(tmp) / "act.safetensors")
            t0 = time.perf_counter()
            m = train_act(args.demos, path, ACTConfig(seed=args.seed), cfg.cell)
            print(f"training: {time.perf_counter() - t0:.1f} s on {m['metrics']['episodes']} demos "
                  f"({m['metrics']['samples']} samples), val L1 {m['metrics']['val_l1']:.4f}")
        net, manifest = load_chunk_policy(path)
        obs = np.zeros(net.obs_dim, np.float32)
        ex = ChunkExecutor(net, chunk_execution_of(cfg, manifest), 1.0)
        mlp = PolicyNet(net.obs_dim, net.act_dim, (128, 128)).eval()
        traced, x = _torchscript(net, obs), torch.as_tensor(obs).unsqueeze(0)
        numpy_only = ChunkInference(net, native=False)
        with torch.inference_mode():
            rows = [(f"chunk policy forward, {ChunkInference(net).backend} (1 obs → K×A)",
                     _timings(lambda: net.predict(obs), args.steps)),
                    ("  the same in numpy", _timings(lambda: numpy_only(obs), args.steps)),
                    ("  the same, frozen TorchScript", _timings(lambda: traced(x), args.steps)),
                    ("  the same, eager torch", _timings(lambda: net(x), args.steps))]
        rows += [("executor step (re-plan every step)", _timings(lambda: ex.step(obs), args.steps)),
                 ("MLP policy forward (reference)", _timings(lambda: mlp.act(obs), args.steps))]
        print(f"{'per control step':<48} {'median ms':>10} {'p99 ms':>8}")
        for name, (med, p99) in rows:
            print(f"{name:<48} {med:>10.3f} {p99:>8.3f}")
        if args.episodes:
            act = evaluate(cfg, path, "nominal", args.episodes)
            skill = evaluate(cfg, "", "nominal", args.episodes)
            print(f"nominal, {args.episodes} evaluation episodes: ACT {act.rate:.3f} [{act.ci95[0]:.3f}, {act.ci95[1]:.3f}], "
                  f"skill {skill.rate:.3f} [{skill.ci95[0]:.3f}, {skill.ci95[1]:.3f}], gap {skill.rate - act.rate:+.3f}")


if __name__ == "__main__":
    main()
