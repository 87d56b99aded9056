"""The reset ledger of a block: frequency, duration, success, manual contact, replaced
parts, discarded and quarantined episodes, by reset state."""

from __future__ import annotations

from hil.resets.fsm import RESET_STATES

__all__ = ["reset_ledger"]


def reset_ledger(records: list[dict], episodes: int) -> dict:
    """records: ResetRecord dicts (from status files or MCAP); episodes: episodes in the block."""
    by_state = {}
    for state in RESET_STATES:
        rows = [r for r in records if r["state"] == state]
        by_state[state] = {
            "count": len(rows),
            "per_episode": len(rows) / max(1, episodes),
            "duration_s": sum(r["duration_s"] for r in rows),
            "mean_duration_s": sum(r["duration_s"] for r in rows) / len(rows) if rows else 0.0,
            "success": sum(r["success"] for r in rows),
            "manual_contact": sum(r["manual_contact"] for r in rows),
            "replaced_parts": sum(r["replaced_parts"] for r in rows),
            "quarantined_episodes": sum(r["quarantined"] for r in rows),
            "failure_actions": sorted({r["outcome"] for r in rows if r["outcome"] != "completed"}),
            "initial_state_shifts": sum(r["initial_state_shift"] for r in rows),
            "human_s": sum(r["human_s"] for r in rows),
        }
    return {"episodes": episodes, "resets": len(records),
            "reset_minutes": sum(r["duration_s"] for r in records) / 60.0,
            "manual_contacts": sum(r["manual_contact"] for r in records),
            "replaced_parts": sum(r["replaced_parts"] for r in records),
            "quarantined_episodes": sum(r["quarantined"] for r in records),
            "initial_state_shifts": sum(r["initial_state_shift"] for r in records),
            "by_state": by_state}
