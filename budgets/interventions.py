"""Interventions against block progress: the table the summary, the report and the plots share."""

from __future__ import annotations

__all__ = ["intervention_table", "intervention_routing"]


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
            "rate": op_steps / max(1, total_steps), "by_steps": rows}


def intervention_routing(iv: dict) -> str:
    """Where the learner replayed a block's intervention steps from (`learner.interventions_to_demo`)."""
    return "the demo and online buffers" if iv.get("to_demo_buffer", True) else "the online buffer only"
