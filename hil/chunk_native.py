"""The chunk policy's forward pass compiled from `hil/chunk_kernel.c`, when a C compiler is there.

Every rollout over an ACT base (the tuning arm's hundreds of episodes, the dataset and
calibration arms, Stage B, the candidate's evaluations) runs the chunk policy at every control
step, and in numpy most of its ~0.2 ms is the overhead of ~60 small operations. The kernel does
the same arithmetic in one call (~0.03 ms). It is built once per host and source with the
system's `cc` (`-O3 -march=native`), cached under `$HIL_DATA_DIR/native/` (else
`~/.cache/hil/native/`), and loaded with ctypes. Without a compiler, or with `HIL_NATIVE=0`,
`load_kernel` returns None and `hil.chunk_inference` runs in numpy: the same outputs to float32
rounding (tests/test_act.py checks both against the torch module).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

__all__ = ["load_kernel", "kernel_status", "NATIVE_ENV"]

NATIVE_ENV = "HIL_NATIVE"  # "0": never build or load the kernel (numpy only)
_SOURCE = Path(__file__).with_name("chunk_kernel.c")
_FLAGS = ("-O3", "-march=native", "-fPIC", "-shared", "-fno-math-errno")
_loaded: dict[str, object] = {}
_status = {"state": "not tried"}


def _cache_dir() -> Path:
    root = os.environ.get("HIL_DATA_DIR")
    return (Path(root) if root else Path.home() / ".cache" / "hil") / "native"


def _host_key() -> str:
    """The CPU's flags decide what -march=native emits: a cache shared between hosts must not mix them."""
    flags = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                flags = line
                break
    except OSError:
        flags = platform.processor()
    return hashlib.sha256(flags.encode()).hexdigest()[:12]


def kernel_status() -> dict:
    """How the last `load_kernel` went: built, loaded from the cache, or why numpy runs instead."""
    return dict(_status)


def load_kernel():
    """The compiled kernel (a ctypes CDLL with `chunk_forward` and `chunk_scratch_floats`), or None."""
    if os.environ.get(NATIVE_ENV, "1") == "0":
        _status.update(state="off", why=f"{NATIVE_ENV}=0")
        return None
    if "lib" in _loaded:
        return _loaded["lib"]
    lib = None
    try:
        lib = _build_and_load()
    except (OSError, subprocess.SubprocessError) as exc:
        _status.update(state="numpy", why=f"{type(exc).__name__}: {str(exc)[:200]}")
    _loaded["lib"] = lib
    return lib


def _build_and_load():
    source = _SOURCE.read_bytes()
    cc = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    if cc is None:
        _status.update(state="numpy", why="no C compiler (cc) on PATH")
        return None
    key = hashlib.sha256(source + " ".join(_FLAGS).encode() + cc.encode()).hexdigest()[:16]
    path = _cache_dir() / f"chunk_kernel-{key}-{_host_key()}.so"
    state = "cached"
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=path.parent) as tmp:
            out = Path(tmp) / path.name
            subprocess.run([cc, *_FLAGS, "-o", str(out), str(_SOURCE), "-lm"], check=True, capture_output=True,
                           timeout=120)
            os.replace(out, path)  # atomic: two processes building at once both end with a whole file
        state = "built"
    lib = ctypes.CDLL(str(path))
    ptr = ctypes.c_void_p  # addresses as ints (ndarray.ctypes.data): a per-call pointer object costs microseconds
    lib.chunk_forward.argtypes = [ptr, ptr, ptr, ctypes.c_float, ptr, ptr]
    lib.chunk_forward.restype = None
    lib.chunk_scratch_floats.argtypes = [ptr]
    lib.chunk_scratch_floats.restype = ctypes.c_long
    _status.update(state=state, path=str(path))
    return lib
