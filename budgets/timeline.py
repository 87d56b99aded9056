"""The training episodes of a run, read once from its MCAP files: one row per episode.

Both the report's meters and its plots are sums over these rows, so the files are read
once per block end (`training_timeline` keeps the last run's rows, keyed by every file's
size and modification time, so a changed file is read again). `episode_topics` is the
one reader the report's parts share (meters, arms, Stage A, the support audit, Stage C):
each file is parsed once per report, and `forget_topics` drops them when it is written.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from hil.records import CHARGE_TOPIC, EPISODE_TOPIC, RESET_TOPIC, STEP_TOPIC, read_topics

__all__ = ["training_timeline", "CONTACT_N", "episode_topics", "forget_topics"]

CONTACT_N = 2.0  # wrist force above which the peg counts as touching (one contact cycle per rising edge)
_cache: dict[tuple, list[list[dict]]] = {}


@lru_cache(maxsize=None)
def _topics_at(path: str, mtime_ns: int, size: int) -> dict:
    return read_topics(Path(path))


def episode_topics(path: Path) -> dict:
    """`hil.records.read_topics`, parsed once per file version (size and mtime) until `forget_topics`.
    Callers must not modify what it returns."""
    st = Path(path).stat()
    return _topics_at(str(path), st.st_mtime_ns, st.st_size)


def forget_topics() -> None:
    _topics_at.cache_clear()


def _episode_row(f: Path, peak_force_n: float, period_s: float) -> dict:
    t = episode_topics(f)
    st = t.get(STEP_TOPIC, [])
    ep = (t.get(EPISODE_TOPIC) or [{}])[-1]
    forces = [s["force_n"] for s in st]
    resets = t.get(RESET_TOPIC, [])
    return {"steps": len(st), "success": bool(ep.get("success", False)),
            "operator_steps": sum(s["intervened"] for s in st),
            "takeovers": ep.get("takeovers", 0),
            "peaks": sum(x > peak_force_n for x in forces),
            "impulse": sum(forces) * period_s,
            "contacts": sum(1 for a, b in zip([0.0] + forces, forces) if b > CONTACT_N >= a),
            "reset_rows": resets,
            "reset_s": sum(r["duration_s"] for r in resets),
            "charged_s": sum(c["seconds"] for c in t.get(CHARGE_TOPIC, [])),
            "pstops": sum(r["state"] == "protective_stop" for r in resets)}


def _per_actor(run_dir: Path, peak_force_n: float, period_s: float) -> list[list[dict]]:
    dirs = sorted(Path(run_dir).glob("actors/*/episodes"))
    files = [sorted(d.glob("*.mcap")) for d in dirs]
    key = (str(Path(run_dir).resolve()), peak_force_n, period_s,
           tuple((str(f), f.stat().st_mtime_ns, f.stat().st_size) for fs in files for f in fs))
    if key not in _cache:
        _cache.clear()  # one run at a time: the block end, or `hil report`
        _cache[key] = [[_episode_row(f, peak_force_n, period_s) for f in fs] for fs in files]
    return _cache[key]


def training_timeline(run_dir: Path, peak_force_n: float, period_s: float, supervised: bool = False) -> list[dict]:
    """One row per training episode, actors interleaved round-robin, with cumulative steps.

    Row fields: steps, success, operator_steps, takeovers, peaks (steps above `peak_force_n`),
    impulse (N·s), contacts, reset_rows (the raw reset records), reset_s, human_s (charged human
    time, plus the whole episode when a person supervises), pstops, cum_steps.
    """
    per_actor = _per_actor(run_dir, peak_force_n, period_s)
    merged, total = [], 0
    for i in range(max((len(r) for r in per_actor), default=0)):
        for rows in per_actor:
            if i < len(rows):
                row = rows[i]
                total += row["steps"]
                human = row["charged_s"] + (row["steps"] * period_s if supervised else 0.0)
                merged.append({**row, "human_s": human, "cum_steps": total})
    return merged
