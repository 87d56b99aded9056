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

    edits = {"eval_episodes": "20", "kpi_success": "1.0", "run": "[]", **values}
    text = _unmetered(Path(source).read_text(), steps)
    for key, value in edits.items():
        text = re.sub(rf"^{key} = .*$", f"{key} = {value}", text, flags=re.M)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "bench-card.toml"
    path.write_text(text)
    for role in OWNER_ROLES:
        sign_card_file(path, role, demo=True)
    return path


def _unmetered(text: str, steps: int) -> str:
    """Every meter of [budget] and [budget.human_by_role] far above what `steps` env steps use
    (env steps, episodes, takeovers, human and reset minutes, contact cycles, force impulse,
    peak-force events, protective stops): a learning curve must not end at the card's exposure
    limit (a sparse-reward block's policy once met contact_cycles = 2 000 at 26 k of 40 k steps)."""
    lines, section = [], ""
    for line in text.splitlines():
        header = re.match(r"^\[([^\]]+)\]\s*$", line)
        if header:
            section = header.group(1).strip()
        elif section in ("budget", "budget.human_by_role"):
            m = re.match(r"^(\w+) = [0-9.]+", line)
            if m:
                line = f"{m.group(1)} = {1000 * max(steps, 1000)}"
        lines.append(line)
    return "\n".join(lines) + "\n"
