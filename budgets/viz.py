"""rerun view of a block (`hil block run --viz PATH.rrd|spawn`, `hil viz RUN_DIR`): per actor,
the TCP trajectory, wrist force, reward beside the evaluator, and authority (0 policy,
1 operator, 2 E-stop) on one `step` timeline; the report's verdict as a text log.

It reads the run's MCAP files, so it works the same at block end and afterwards;
camera frames are shown when the block's cell had cameras (they are then in the MCAP).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

import base64

from hil.records import CAMERA_TOPIC, EPISODE_TOPIC, STEP_TOPIC, read_topics

__all__ = ["write_rerun"]

_AUTHORITY = {"policy": 0.0, "operator": 1.0, "hold": 1.5, "estop": 2.0}


def write_rerun(run_dir: Path, target: str, max_episodes: int = 400) -> str:
    """target: a path ending in .rrd (written) or "spawn" (a viewer). Returns what was written."""
    import rerun as rr

    run_dir = Path(run_dir)
    rr.init(f"hil-{run_dir.name}", spawn=False)
    if target == "spawn":
        rr.spawn()
        where = "a spawned rerun viewer"
    else:
        rr.save(target)
        where = target
    for actor_dir in sorted(run_dir.glob("actors/*/episodes")):
        actor = actor_dir.parent.name
        tick = 0
        for f in sorted(actor_dir.glob("*.mcap"))[:max_episodes]:
            topics = read_topics(f)
            steps = topics.get(STEP_TOPIC, [])
            if not steps:
                continue
            pts = np.array([s["next_obs"][:3] for s in steps], np.float32)
            ep = (topics.get(EPISODE_TOPIC) or [{}])[-1]
            color = (40, 180, 60) if ep.get("success") else (200, 60, 40)
            rr.set_time("step", sequence=tick + len(steps))
            rr.log(f"{actor}/trajectory/ep{steps[0]['episode']:05d}", rr.LineStrips3D([pts], colors=[color]))
            frames = {}
            for m in topics.get(CAMERA_TOPIC, []):
                frames.setdefault(m["timestamp"]["sec"] * 1_000_000_000 + m["timestamp"]["nsec"], []).append(m)
            for s in steps:
                tick += 1
                for m in frames.get(int(s["cell_time_s"] * 1e9), []):  # the writer's own stamp
                    rr.set_time("step", sequence=tick)
                    img = np.frombuffer(base64.b64decode(m["data"]), np.uint8).reshape(m["height"], m["width"], 3)
                    rr.log(f"{actor}/camera/{m['frame_id']}", rr.Image(img))
                rr.set_time("step", sequence=tick)
                rr.log(f"{actor}/force_n", rr.Scalars(s["force_n"]))
                rr.log(f"{actor}/reward", rr.Scalars(s["reward"]))
                rr.log(f"{actor}/evaluator_success", rr.Scalars(float(s["success"])))
                rr.log(f"{actor}/authority", rr.Scalars(_AUTHORITY.get(s.get("authority", "policy"), 0.0)))
                if s.get("classifier_prob", -1.0) >= 0:
                    rr.log(f"{actor}/classifier_prob", rr.Scalars(s["classifier_prob"]))
    report = run_dir / "report" / "report.md"
    if report.is_file():
        rr.log("report", rr.TextDocument(report.read_text(), media_type="text/markdown"), static=True)
    rr.disconnect()
    return where
