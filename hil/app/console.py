"""Progress lines for long commands: one updating line on a terminal, a line every tenth
item (and the last) otherwise, so CI logs stay readable."""

from __future__ import annotations

import sys
from collections.abc import Callable

__all__ = ["progress"]


def progress(label: str, extra: Callable[[tuple], str] | None = None) -> Callable[..., None]:
    """A `progress(i, n, *extra)` callback for `label`; `extra` formats the trailing values."""
    def show(i: int, n: int, *values) -> None:
        tail = extra(values) if extra and values else ("  " + ", ".join(map(_number, values)) if values else "")
        if sys.stderr.isatty():
            print(f"\r  {label} {i}/{n}{tail}", end="\n" if i == n else "", file=sys.stderr, flush=True)
        elif i == n or i % 10 == 0:
            print(f"  {label} {i}/{n}{tail}", file=sys.stderr, flush=True)
    return show


def _number(value) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)
