"""The host line every benchmark prints beside its timings: they differ by host."""

from __future__ import annotations

import subprocess

import torch

__all__ = ["host_line"]


def host_line() -> str:
    """`lscpu`'s model name, family/model and the widest vector units, for every timing printed."""
    try:
        info = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return "host: lscpu unavailable"
    fields = dict(line.split(":", 1) for line in info.splitlines() if ":" in line)
    flags = fields.get("Flags", "").split()
    vec = [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_tile") if f in flags]
    return (f"host: {fields.get('Model name', '?').strip()} (family {fields.get('CPU family', '?').strip()}, model "
            f"{fields.get('Model', '?').strip()}), {fields.get('CPU(s)', '?').strip()} CPUs, "
            f"{' '.join(vec) or 'no AVX2'}; torch {torch.__version__}, {torch.backends.cpu.get_cpu_capability()}")
