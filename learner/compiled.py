"""torch.compile for the learner's loss functions, with a clean way back to eager mode.

`learner.compile = true` compiles the critic and actor losses (forward and backward) with
inductor, which on the CPU writes and builds C++ kernels: a C++ compiler must be on the
machine. Where none is, or compilation or its first forward-and-backward fails, the learner
runs eager from then on and says so in one warning line. Compilation never fails a block.
"""

from __future__ import annotations

import logging
import os
import shutil
from collections.abc import Callable
from typing import Any

import torch

__all__ = ["CompiledLoss", "compiler_missing"]
log = logging.getLogger("hil.learner")


def compiler_missing() -> str:
    """'' when a C++ compiler inductor can use is on PATH (or in $CXX), else why not."""
    cxx = os.environ.get("CXX", "")
    if cxx and shutil.which(cxx):
        return ""
    if any(shutil.which(c) for c in ("g++", "c++", "clang++")):
        return ""
    return "no C++ compiler on PATH (g++, c++, clang++ or $CXX)"


def _reason(exc: BaseException) -> str:
    """One line: the exception and, for a wrapped one (inductor's BackendCompilerFailed), the
    first line of what it wraps (CppCompileError: C++ compile error)."""
    root = getattr(exc, "inner_exception", None) or exc.__cause__ or exc
    head = next((line for line in str(root).splitlines() if line.strip()), "")
    kind = type(exc).__name__ if root is exc else f"{type(exc).__name__} ({type(root).__name__})"
    return f"{kind}: {head}" if head else kind


class CompiledLoss:
    """`loss(*tensors)` through torch.compile when `enabled` and possible, else eager.

    The first call runs the compiled function's forward and backward once (a probe on that
    call's inputs, gradients cleared afterwards) so that a failure in either shows up here,
    where it can still fall back, rather than inside the caller's `backward()`."""

    def __init__(self, fn: Callable[..., Any], name: str, enabled: bool,
                 params: Callable[[], list[torch.nn.Parameter]]) -> None:
        self.fn, self.name, self.params = fn, name, params
        self.compiled: Callable[..., Any] | None = None
        self.fallback = ""  # why this loss runs eager ('' while compiled, or when never asked)
        self._probed = False
        if enabled:
            missing = compiler_missing()
            if missing:
                self._fall_back(missing)
            else:
                try:
                    self.compiled = torch.compile(fn, dynamic=False)
                except Exception as exc:  # noqa: BLE001 - any failure means eager
                    self._fall_back(exc)

    @property
    def active(self) -> bool:
        return self.compiled is not None

    def _fall_back(self, why: str | BaseException) -> None:
        if isinstance(why, BaseException):
            why = _reason(why)
        self.compiled, self.fallback = None, (why.splitlines() or ["failed"])[0][:240]
        log.warning("learner: torch.compile of the %s loss fell back to eager mode (%s)", self.name, self.fallback)

    def __call__(self, *args: torch.Tensor) -> Any:
        if self.compiled is not None and not self._probed:
            self._probed = True
            try:
                out = self.compiled(*args)
                first = out[0] if isinstance(out, tuple) else out
                first.backward()
                for p in self.params():
                    p.grad = None
            except Exception as exc:  # noqa: BLE001
                self._fall_back(exc)
        if self.compiled is not None:
            try:
                return self.compiled(*args)
            except Exception as exc:  # noqa: BLE001 - e.g. a recompilation that fails
                self._fall_back(exc)
        return self.fn(*args)
