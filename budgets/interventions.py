"""Interventions against block progress: the table the summary, the report and the plots share."""

from __future__ import annotations

import math

__all__ = ["intervention_table", "intervention_routing", "intervention_trend"]


def intervention_table(episodes: list[tuple[int, int, int, int, bool]], bins: int = 5) -> dict:
    """Intervention rate (operator steps / steps) and success against block progress.

    episodes: (actor steps so far, takeovers, operator steps, episode steps, success)."""
    total_steps = sum(e[3] for e in episodes)
    op_steps = sum(e[2] for e in episodes)
    rows = []
    if episodes:
        ordered = sorted(episodes)
        size = max(1, -(-len(ordered) // bins))
        for i in range(0, len(ordered), size):
            chunk = ordered[i:i + size]
            steps = sum(e[3] for e in chunk)
            rows.append({"steps_upto": chunk[-1][0], "episodes": len(chunk),
                         "takeovers_per_episode": sum(e[1] for e in chunk) / len(chunk),
                         "rate": sum(e[2] for e in chunk) / max(1, steps),
                         "success": sum(e[4] for e in chunk) / len(chunk)})
    return {"takeovers": sum(e[1] for e in episodes), "intervention_steps": op_steps,
            "rate": op_steps / max(1, total_steps), "by_steps": rows, "trend": intervention_trend(episodes)}


def intervention_trend(episodes: list[tuple[int, int, int, int, bool]]) -> dict:
    """The per-episode intervention rate against block progress (0 → 1): least-squares slope
    with its 95 % interval (normal approximation), and whether it falls, stays flat or rises.
    The card's hypothesis is that interventions fall as the policy learns."""
    pts = [(e[0], e[2] / max(1, e[3])) for e in sorted(episodes)]
    n = len(pts)
    if n < 3 or not any(y for _, y in pts):
        return {"episodes": n, "slope": None, "ci95": None, "direction": "none" if n >= 3 else "too few episodes"}
    last = max(x for x, _ in pts) or 1
    xs, ys = [x / last for x, _ in pts], [y for _, y in pts]
    mx, my = sum(xs) / n, sum(ys) / n
    sxx = sum((x - mx) ** 2 for x in xs)
    if sxx == 0:
        return {"episodes": n, "slope": None, "ci95": None, "direction": "too few episodes"}
    slope = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sxx
    resid = sum((y - my - slope * (x - mx)) ** 2 for x, y in zip(xs, ys))
    se = math.sqrt(resid / (n - 2) / sxx)
    lo, hi = slope - 1.96 * se, slope + 1.96 * se
    direction = "falling" if hi < 0 else "rising" if lo > 0 else "flat"
    return {"episodes": n, "slope": slope, "ci95": [lo, hi], "direction": direction}


def intervention_routing(iv: dict) -> str:
    """Where the learner replayed a block's intervention steps from (`learner.interventions_to_demo`)."""
    return "the demo and online buffers" if iv.get("to_demo_buffer", True) else "the online buffer only"
