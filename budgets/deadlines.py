"""The deadline gate, from the real clock: every recorded step's action age (observation →
send on the actor's clock, less the time the simulated cell was deliberately held still) and
its queue delay (command ready → send), over the training episodes and the evaluations,
against the card's pre-registered deadline.

A step whose age exceeds the deadline is a miss whether or not Π_C caught it (Π_C holds on
its own configured deadline; the card's may be stricter). The gate allows at most
`max_deadline_misses` misses, or `max_deadline_miss_rate` of the steps where that is more,
in each of training and evaluation.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hil.budgets.timeline import episode_topics
from hil.records import STEP_TOPIC

__all__ = ["action_ages", "deadline_gate", "SOURCES"]

# where each source's MCAP episodes are, under the block's folder
SOURCES = {"training": ("actors/*/episodes/*.mcap",), "evaluation": ("eval/*/*.mcap",)}


def action_ages(files: list[Path]) -> tuple[np.ndarray, np.ndarray]:
    """(ages, queue delays), (N,) s each, of every step in `files` that somebody commanded
    (E-stop and hold steps send nothing: they have no age)."""
    ages, queues = [], []
    for f in files:
        for s in episode_topics(f).get(STEP_TOPIC, []):
            if s["authority"] in ("policy", "operator"):
                ages.append(float(s.get("action_age_s", 0.0)))
                queues.append(float(s.get("queue_delay_s", 0.0)))
    return np.asarray(ages), np.asarray(queues)


def _summary(ages: np.ndarray, queues: np.ndarray, deadline_s: float, max_misses: int, max_rate: float) -> dict:
    n = int(ages.size)
    misses = int(np.sum(ages > deadline_s))
    allowed = max(max_misses, int(max_rate * n))
    q = (lambda a, p: float(np.percentile(a, p)) if a.size else 0.0)  # noqa: E731
    return {"steps": n, "misses": misses, "allowed": allowed, "pass": misses <= allowed if n else None,
            "age_p50_ms": 1e3 * q(ages, 50), "age_p99_ms": 1e3 * q(ages, 99),
            "age_max_ms": 1e3 * (float(ages.max()) if n else 0.0), "queue_p99_ms": 1e3 * q(queues, 99)}


def deadline_gate(run_dir: Path, deadline_s: float, max_misses: int, max_rate: float) -> dict:
    """The gate over training and evaluation: `pass` None when neither holds a step."""
    run_dir = Path(run_dir)
    parts = {}
    for name, patterns in SOURCES.items():
        files = sorted({p for pat in patterns for p in run_dir.glob(pat)})
        parts[name] = _summary(*action_ages(files), deadline_s, max_misses, max_rate)
    ran = [p for p in parts.values() if p["pass"] is not None]
    ok = all(p["pass"] for p in ran) if ran else None
    detail = "; ".join(
        f"{name}: {p['misses']} of {p['steps']} actions older than {deadline_s * 1e3:.0f} ms (≤ {p['allowed']} "
        f"allowed), age p50 {p['age_p50_ms']:.2f} / p99 {p['age_p99_ms']:.2f} / max {p['age_max_ms']:.1f} ms, "
        f"queue p99 {p['queue_p99_ms']:.2f} ms"
        for name, p in parts.items() if p["steps"]) or "no recorded step"
    return {"pass": ok, "deadline_s": deadline_s, **parts, "detail": detail}
