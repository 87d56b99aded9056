"""torch.compile for the learner's loss functions, with a clean way back to eager mode.

`learner.compile = true` compiles the critic and actor losses (forward and backward) with
inductor, which on the CPU writes and builds C++ kernels: a C++ compiler must be on the
machine. The learner runs eager from then on, and says so in one warning line, where:
- no compiler is on the machine;
- compilation or the first forward-and-backward fails, also after one retry in a fresh
  inductor cache (a shared cache left by another machine or torch build has been seen to
  hold kernels that no longer build: "'at::vec' has not been declared");
- the compiled forward-and-backward, timed against eager's on the first update's inputs,
  is not `learner.compile_min_speedup` times as fast (1.4-1.7x on the development hosts;
  the 0.6x once seen was scalar kernels, see `clean_inductor_subprocesses`).
Compilation never fails a block.

A measured "slower" is remembered per host ($HIL_DATA_DIR/compile-decisions.json, keyed by
the processor's model and flags, torch's version, the threads, the loss and its shapes): the
next learner with the same key runs eager from its first update instead of spending the
compilation (20-46 s on a 2-core host) to learn it again. Delete the file to measure again.
"""

from __future__ import annotations

import atexit
import hashlib
import json
import logging
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

__all__ = ["CompiledLoss", "clean_inductor_subprocesses", "compiler_missing", "decisions_file", "vector_isa"]
log = logging.getLogger("hil.learner")
_TIMED_CALLS = 5  # forward-and-backward pairs per variant when deciding compiled or eager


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


def use_fresh_inductor_cache() -> str:
    """Point inductor at a new, empty cache folder for the rest of this process (removed at
    exit); returns its path."""
    from torch._inductor.utils import clear_caches

    folder = tempfile.mkdtemp(prefix="hil-inductor-")
    atexit.register(shutil.rmtree, folder, True)
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = folder
    clear_caches()
    return folder


def _shadows_operator(entry: str) -> bool:
    """Whether a sys.path entry ('' is the working folder) holds hil's top-level `operator/`
    package or another `operator` that is not the standard library's."""
    folder = Path(entry or ".").resolve()
    if folder == Path(os.__file__).resolve().parent:
        return False  # the standard library's own operator.py
    return (folder / "operator.py").is_file() or (folder / "operator" / "__init__.py").is_file()


def clean_inductor_subprocesses() -> None:
    """Give inductor's child processes a path on which `operator` is the standard library's.

    Inductor starts children of its own (the probe that finds the vector instruction set, a
    `python -c` that loads a test library, among them). Their PYTHONPATH is this process's
    sys.path, and a `-c` child also puts its working folder first. Where either holds hil's
    repository root (its top-level `operator/` folder), the child's `import operator` finds
    hil's folder, the probe fails, and the kernels are built
    without vector instructions, with no message: the compiled critic loss took 10.3 ms per
    forward-and-backward so, against 3.5 ms (AMD EPYC family 25 model 1, AVX2), and the
    learner then measured compilation "slower" and ran eager. So, for this process's
    lifetime: PYTHONSAFEPATH (no working folder on a child's path) and TORCH_CUSTOM_PYTHONPATH
    without such entries. The block's processes already run with PYTHONSAFEPATH."""
    os.environ["PYTHONSAFEPATH"] = "1"
    os.environ["TORCH_CUSTOM_PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p and not _shadows_operator(p))


def vector_isa() -> str:
    """The vector instruction set inductor writes its CPU kernels for ("avx2", "avx512", ...;
    "INVALID_VEC_ISA" means scalar kernels), found with `clean_inductor_subprocesses`."""
    clean_inductor_subprocesses()
    try:
        from torch._inductor.cpu_vec_isa import pick_vec_isa

        return str(pick_vec_isa())
    except Exception as exc:  # noqa: BLE001 - a torch without this module: say so, compile anyway
        return f"unknown ({type(exc).__name__})"


def use_own_inductor_cache() -> None:
    """Inductor's kernels in a cache of the learner's own, one per host and torch
    ($HIL_DATA_DIR/inductor/...), unless the user chose one (TORCHINDUCTOR_CACHE_DIR).

    With inductor's shared default cache (/tmp/torchinductor_$USER), after processes whose ISA
    probe had failed (see `clean_inductor_subprocesses`) had used it, the same losses ran
    0.6x or 1.5x eager depending on what a process had imported first (how the old entries
    were picked up was not pinned down); a fresh cache gave 1.4-1.6x every time."""
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir
    from torch._inductor.utils import clear_caches

    chosen = os.environ.get("TORCHINDUCTOR_CACHE_DIR", "")
    if chosen and os.path.abspath(chosen) != os.path.abspath(default_cache_dir()):
        return  # the user's choice, or the fresh one `use_fresh_inductor_cache` moved to

    from hil.budgets.owners import data_dir

    os.environ["TORCHINDUCTOR_CACHE_DIR"] = str(data_dir() / "inductor" / f"{_host()}-torch{torch.__version__}")
    clear_caches()  # inductor's in-process memo of the old folder


def decisions_file() -> Path:
    from hil.budgets.owners import data_dir

    return data_dir() / "compile-decisions.json"


def _host() -> str:
    """The processor's model name and flags (what inductor's kernels depend on), hashed."""
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        info = ""
    lines = [line for line in info.splitlines() if line.startswith(("model name", "flags"))][:2]
    return hashlib.sha256("\n".join(lines).encode()).hexdigest()[:16]


def decision_key(name: str, args: tuple, params: list[torch.nn.Parameter], variant: str = "") -> str:
    """`variant`: what else the compiled graph depends on (the critic's matmul backend)."""
    shapes = [tuple(a.shape) if isinstance(a, torch.Tensor) else None for a in args]
    parts = [_host(), torch.__version__, str(torch.get_num_threads()), name, repr(shapes),
             repr([tuple(p.shape) for p in params])] + ([variant] if variant else [])
    return hashlib.sha256("|".join(parts).encode()).hexdigest()[:24]


def _load_decisions() -> dict:
    try:
        return json.loads(decisions_file().read_text())
    except (OSError, ValueError):
        return {}


def _remember(key: str, record: dict) -> None:
    """Best effort: a read-only or full data folder only costs the next learner the measurement."""
    try:
        path = decisions_file()
        path.parent.mkdir(parents=True, exist_ok=True)
        decisions = {**_load_decisions(), key: record}
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(decisions, indent=1))
        os.replace(tmp, path)
    except OSError as exc:
        log.info("learner: could not remember the compile decision (%s)", exc)


def _forward_backward(fn: Callable[..., Any], args: tuple, params: list[torch.nn.Parameter]) -> float:
    """Seconds for one forward and backward of fn(*args); the gradients are cleared."""
    t0 = time.perf_counter()
    out = fn(*args)
    (out[0] if isinstance(out, tuple) else out).backward()
    seconds = time.perf_counter() - t0
    for p in params:
        p.grad = None
    return seconds


class CompiledLoss:
    """`loss(*tensors)` through torch.compile when `enabled`, possible and faster, else eager.

    The first call runs the compiled function's forward and backward once (a probe on that
    call's inputs, gradients cleared afterwards) so that a failure in either shows up here,
    where it can still fall back, rather than inside the caller's `backward()`. It then times
    compiled against eager on the same inputs and keeps compiled only if it is at least
    `min_speedup` times as fast."""

    def __init__(self, fn: Callable[..., Any], name: str, enabled: bool,
                 params: Callable[[], list[torch.nn.Parameter]], min_speedup: float = 0.0, variant: str = "") -> None:
        self.fn, self.name, self.params, self.min_speedup = fn, name, params, min_speedup
        self.variant = variant  # part of the remembered decision's key
        self.compiled: Callable[..., Any] | None = None
        self.fallback = ""  # why this loss runs eager ('' while compiled, or when never asked)
        self.speedup = 0.0  # eager / compiled forward-and-backward time, once measured
        self.fresh_cache = ""  # the fresh inductor cache a failed first compilation moved to
        self.isa = ""  # the vector instruction set of the compiled kernels (`vector_isa`)
        self._probed = False
        if enabled:
            missing = compiler_missing()
            if missing:
                self._fall_back(missing)
            else:
                use_own_inductor_cache()
                self.isa = vector_isa()
                try:
                    self.compiled = torch.compile(fn, dynamic=False)
                except Exception as exc:  # noqa: BLE001 - any failure means eager
                    self._fall_back(exc)

    @property
    def active(self) -> bool:
        return self.compiled is not None

    @property
    def probed(self) -> bool:
        """Whether the first compiled call (compilation, probe, timing) has happened."""
        return self._probed

    def _fall_back(self, why: str | BaseException) -> None:
        if isinstance(why, BaseException):
            why = _reason(why)
        self.compiled, self.fallback = None, (why.splitlines() or ["failed"])[0][:240]
        log.warning("learner: torch.compile of the %s loss fell back to eager mode (%s)", self.name, self.fallback)

    def _probe(self, args: tuple) -> None:
        key = decision_key(self.name, args, self.params(), self.variant) if self.min_speedup > 0.0 else ""
        known = _load_decisions().get(key) if key else None
        if known and known.get("speedup", 0.0) < self.min_speedup:  # measured on this host before
            self.speedup = known["speedup"]
            self._fall_back(f"slower than needed on this machine ({known['speedup']:.2f}x, measured "
                            f"{known.get('when', 'before')}; {decisions_file()} holds it)")
            return
        try:
            _forward_backward(self.compiled, args, self.params())
        except Exception:  # noqa: BLE001 - once more from an empty cache, then eager
            try:
                self.fresh_cache = os.environ.get("TORCHINDUCTOR_CACHE_DIR", "") if _fresh_already() \
                    else use_fresh_inductor_cache()
                self.compiled = torch.compile(self.fn, dynamic=False)
                _forward_backward(self.compiled, args, self.params())
            except Exception as exc:  # noqa: BLE001
                self._fall_back(exc)
                return
        if self.min_speedup <= 0.0:
            return
        params = self.params()
        compiled_s = eager_s = float("inf")
        for _ in range(_TIMED_CALLS):  # alternating, each variant's best: the machine is shared
            compiled_s = min(compiled_s, _forward_backward(self.compiled, args, params))
            eager_s = min(eager_s, _forward_backward(self.fn, args, params))
        self.speedup = eager_s / compiled_s
        _remember(key, {"speedup": round(self.speedup, 3), "compiled_ms": round(compiled_s * 1e3, 3),
                        "eager_ms": round(eager_s * 1e3, 3), "when": time.strftime("%Y-%m-%d")})
        if self.speedup < self.min_speedup:
            self._fall_back(f"slower than needed on this machine: compiled {compiled_s * 1e3:.2f} ms, eager "
                            f"{eager_s * 1e3:.2f} ms per forward-and-backward ({self.speedup:.2f}x, "
                            f"learner.compile_min_speedup {self.min_speedup:g})")

    def __call__(self, *args: torch.Tensor) -> Any:
        if self.compiled is not None and not self._probed:
            self._probed = True
            self._probe(args)
        if self.compiled is not None:
            try:
                return self.compiled(*args)
            except Exception as exc:  # noqa: BLE001 - e.g. a recompilation that fails
                self._fall_back(exc)
        return self.fn(*args)


def _fresh_already() -> bool:
    """Whether this process already moved inductor to a fresh cache (the other loss did)."""
    return os.path.basename(os.environ.get("TORCHINDUCTOR_CACHE_DIR", "")).startswith("hil-inductor-")
