"""The rerun view of a finished block (`hil block run --viz PATH.rrd|spawn`, `hil report --viz`),
replayed from its records with the same `hil.viewlog.ViewLog` calls the live view makes
(`--viz live`), so both hold the same entities: per actor the steps, frames and episodes from
the MCAP files; for the block the learner's metrics.jsonl, the keeper's burn.jsonl and the
report as a text document.

Camera frames are shown when the block's MCAP files hold them (a cell with cameras).
"""

from __future__ import annotations

import base64
import json
from pathlib import Path

import numpy as np

from hil.records import CAMERA_TOPIC, EPISODE_TOPIC, STEP_TOPIC, read_topics
from hil.viewlog import ViewLog

__all__ = ["write_rerun", "replay_into"]


def _rows(path: Path) -> list[dict]:
    """The JSON lines of `path` ([] when absent); a torn last line (a killed writer) is skipped."""
    rows = []
    if path.is_file():
        for line in path.read_text().splitlines():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return rows


def _recording_id(run_dir: Path) -> str:
    """The block id (transport.block), as the live view's processes use it; else the folder name."""
    try:
        import tomllib

        return tomllib.loads((run_dir / "config.toml").read_text())["transport"]["block"] or run_dir.name
    except (OSError, KeyError, ValueError):
        return run_dir.name


def replay_into(view: ViewLog, run_dir: Path, max_episodes: int = 400) -> None:
    """Log the block in `run_dir` into `view`."""
    for actor_dir in sorted(run_dir.glob("actors/*/episodes")):
        actor = actor_dir.parent.name
        tick = 0
        for f in sorted(actor_dir.glob("*.mcap"))[:max_episodes]:
            topics = read_topics(f)
            steps = topics.get(STEP_TOPIC, [])
            if not steps:
                continue
            frames: dict[int, dict[str, np.ndarray]] = {}
            for m in topics.get(CAMERA_TOPIC, []):
                img = np.frombuffer(base64.b64decode(m["data"]), np.uint8).reshape(m["height"], m["width"], 3)
                frames.setdefault(m["timestamp"]["sec"] * 1_000_000_000 + m["timestamp"]["nsec"], {})[m["frame_id"]] = img
            for s in steps:
                tick += 1
                view.frames(actor, tick, frames.get(int(s["cell_time_s"] * 1e9), {}))  # the writer's own stamp
                view.step(actor, tick, s)
            ep = (topics.get(EPISODE_TOPIC) or [{}])[-1]
            view.episode(actor, tick, steps[0]["episode"], [s["next_obs"][:3] for s in steps], bool(ep.get("success")))
    for row in _rows(run_dir / "learner" / "metrics.jsonl"):
        view.learner(row)
    for row in _rows(run_dir / "keeper" / "burn.jsonl"):
        view.budget(row)
    report = run_dir / "report" / "report.md"
    if report.is_file():
        view.text("report", report.read_text())


def write_rerun(run_dir: Path, target: str, max_episodes: int = 400) -> str:
    """target: a path ending in .rrd (written) or "spawn" (a viewer). Returns what was written."""
    if target != "spawn" and not target.endswith(".rrd"):
        raise ValueError(f"--viz after the block takes PATH.rrd or spawn, got {target!r} (live is for a running block)")
    run_dir = Path(run_dir)
    rid = _recording_id(run_dir)
    view = ViewLog.spawn(rid) if target == "spawn" else ViewLog.to_file(target, rid)
    try:
        replay_into(view, run_dir, max_episodes)
    finally:
        view.close()
    return view.where
