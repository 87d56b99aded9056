"""The card a learning benchmark runs its blocks under: the experiment's own card with a short
block evaluation (the benchmark evaluates the checkpoints itself), a KPI of 1.0 (so no early
NO_RL), no cheaper arms (they add minutes and measure nothing about learning) and budgets that
never halt; signed again with the shipped demo keys, as the edit voids the owners' signatures."""

from __future__ import annotations

import re
from pathlib import Path

__all__ = ["bench_card"]


def bench_card(source: Path, out: Path, steps: int, **values) -> Path:
    """Write OUT/bench-card.toml from `source` with the benchmark's values (`values` adds or
    overrides top-level `key = value` lines, TOML literals as strings) and sign it; returns the path."""
    from hil.budgets.card import sign_card_file
    from hil.budgets.owners import OWNER_ROLES

    edits = {"eval_episodes": "20", "kpi_success": "1.0", "env_steps": str(10 * steps), "takeovers": "100000",
             "episodes": "100000", "run": "[]", **values}
    text = Path(source).read_text()
    for key, value in edits.items():
        text = re.sub(rf"^{key} = .*$", f"{key} = {value}", text, flags=re.M)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "bench-card.toml"
    path.write_text(text)
    for role in OWNER_ROLES:
        sign_card_file(path, role, demo=True)
    return path
