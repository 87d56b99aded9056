"""The critic's batched matrix products, on the BLAS that is fastest on this host.

torch's CPU build does its float32 matrix products in Intel MKL. On AMD processors MKL has
been measured at 30–35 GFLOP/s for the critic's (E, B, H) × (E, H, H) products, where
numpy's bundled OpenBLAS ran the same products at 40–76 GFLOP/s in the same process
(NOTES.md, issue 31). Which library wins depends on the processor, so `learner.gemm`:
- "torch": torch.baddbmm (MKL);
- "openblas": numpy.matmul on the same memory (no copies), inside an autograd Function
  whose backward is two more numpy products and a sum;
- "auto" (the default): time one critic forward-and-backward with each, alternating, on
  this host at the block's own sizes, and keep the faster. The choice and both timings go
  to the learner's status, the block summary and the report.

OpenBLAS's own thread pool is held to `learner.torch_threads` threads, so that the two
libraries never oversubscribe the learner's cores.
"""

from __future__ import annotations

import functools
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

__all__ = ["GEMMS", "GemmChoice", "Baddbmm", "openblas_baddbmm", "for_compile", "choose_gemm", "limit_openblas_threads"]
log = logging.getLogger("hil.learner")
GEMMS = ("auto", "torch", "openblas")
Baddbmm = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]  # (bias, x, w) → bias + x @ w


class _OpenBlasBaddbmm(torch.autograd.Function):
    """bias (E, 1, N) + x (E, B, K) @ w (E, K, N) → (E, B, N), every product in numpy."""

    @staticmethod
    def forward(ctx, bias: torch.Tensor, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:  # noqa: D102
        ctx.save_for_backward(x, w)
        out = torch.from_numpy(np.matmul(x.detach().numpy(), w.detach().numpy()))
        out += bias.detach()
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor):  # noqa: D102
        x, w = ctx.saved_tensors
        g = grad.contiguous().numpy()
        need_bias, need_x, need_w = ctx.needs_input_grad
        gx = torch.from_numpy(np.matmul(g, w.detach().numpy().transpose(0, 2, 1))) if need_x else None
        gw = torch.from_numpy(np.matmul(x.detach().numpy().transpose(0, 2, 1), g)) if need_w else None
        gb = grad.sum(1, keepdim=True) if need_bias else None
        return gb, gx, gw


def openblas_baddbmm(bias: torch.Tensor, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """torch.baddbmm(bias, x, w) with the products in numpy's OpenBLAS; differentiable. Under
    torch.compile call it through `for_compile` (numpy inside: it must stay an opaque call)."""
    return _OpenBlasBaddbmm.apply(bias, x, w)


@functools.cache
def for_compile(fn: Baddbmm) -> Baddbmm:
    """`fn` as a compiled loss must call it: torch's own product as it is, the numpy one wrapped
    by torch.compiler.disable so that dynamo leaves it a call and never traces into it. Done
    here, not with a decorator at import, because the decorator imports torch._dynamo (~1.2 s and
    ~840 modules) in every learner, eager ones too. Cached: one wrapper per product."""
    return fn if fn is torch.baddbmm else torch.compiler.disable(fn)


def limit_openblas_threads(threads: int) -> None:
    """Hold numpy's BLAS pool to `threads` for the rest of this process (threadpoolctl)."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=threads, user_api="blas")


@dataclass(frozen=True)
class GemmChoice:
    """Which products the critic runs and why: `timings_ms` holds the best forward-and-backward
    time of each backend measured on this host ({} when the config named one)."""

    name: str  # "torch" or "openblas"
    requested: str  # learner.gemm
    timings_ms: dict[str, float]

    def as_status(self) -> dict:
        return {"gemm": self.name, "gemm_requested": self.requested, "gemm_timings_ms": self.timings_ms}


BACKENDS: dict[str, Baddbmm] = {"torch": torch.baddbmm, "openblas": openblas_baddbmm}


def choose_gemm(requested: str, forward_backward: Callable[[Baddbmm], None], repeats: int = 8) -> GemmChoice:
    """The backend to use: `requested` unless it is "auto", else the faster of torch and openblas
    at `forward_backward(baddbmm)` (one critic loss forward and backward with those products),
    alternating `repeats` times and keeping each one's best: the machine is shared."""
    if requested not in GEMMS:
        raise ValueError(f"learner.gemm must be one of {', '.join(GEMMS)}, got {requested!r}")
    if requested != "auto":
        return GemmChoice(requested, requested, {})
    best = {name: float("inf") for name in BACKENDS}
    for fn in BACKENDS.values():
        forward_backward(fn)  # warm-up: first-call allocations and thread pools
    for _ in range(repeats):
        for name, fn in BACKENDS.items():
            t0 = time.perf_counter()
            forward_backward(fn)
            best[name] = min(best[name], time.perf_counter() - t0)
    name = min(best, key=best.get)
    timings = {k: round(v * 1e3, 3) for k, v in best.items()}
    log.info("learner: critic products on %s (forward-and-backward %s)", name,
             ", ".join(f"{k} {v:.2f} ms" for k, v in timings.items()))
    return GemmChoice(name, requested, timings)
