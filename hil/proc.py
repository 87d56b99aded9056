"""What every block process does before its loop: load the config, catch signals, settle the GC.

The actor, learner, keeper and operator processes share this start-up, so it lives
here once. `settle_gc` matters for latency: CPython's full (generation 2) collection
walks every tracked object, and after `import torch` that is several hundred thousand
of them — a pause of ~150 ms that stalled every in-flight transition at once
(measured with `bench/transport.py`). Freezing what start-up allocated takes those
objects out of every later collection; what the loop allocates is still collected.
"""

from __future__ import annotations

import argparse
import gc
import signal
import sys
from pathlib import Path
from typing import Callable

from hil.config import ConfigError, HilConfig, load_config

__all__ = ["add_config_arguments", "settle_gc", "stop_on_signals", "load_config_or_none"]


def add_config_arguments(p: argparse.ArgumentParser) -> None:
    """`--config FILE` and repeatable `--set KEY=VALUE`, as every block process takes them."""
    p.add_argument("--config", type=Path, default=None, help="TOML config (the block's frozen config.toml)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config value, e.g. --set learner.utd=4 (repeatable)")


def settle_gc() -> None:
    """Collect once, then move every surviving object into the permanent generation."""
    gc.collect()
    gc.freeze()


def stop_on_signals(on_stop: Callable[[], None] | None = None) -> Callable[[], bool]:
    """Install SIGTERM/SIGINT handlers that set a flag (and call `on_stop`); returns the flag's reader."""
    flag = {"stop": False}

    def handler(signum, frame) -> None:
        flag["stop"] = True
        if on_stop is not None:
            on_stop()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return lambda: flag["stop"]


def load_config_or_none(prog: str, path: Path | None, overrides: list[str]) -> HilConfig | None:
    """The config, or None after printing `prog: <why>` to stderr (the caller exits 2)."""
    try:
        return load_config(path, overrides)
    except ConfigError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return None
