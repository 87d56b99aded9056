"""`hil export lerobot DIR OUT`: a block's demos and interventions as a LeRobotDataset (v3.0)."""

from __future__ import annotations

import sys
from pathlib import Path

from hil.app.console import progress

__all__ = ["add_export_commands"]


def _export_lerobot(args) -> int:
    from hil import ENV_ID
    from hil.cell.layout import STATE_LAYOUT
    from hil.config import load_config
    from hil.lerobot_export import export_lerobot

    run = Path(args.run_dir)
    if not (run / "config.toml").is_file():
        print(f"hil export lerobot: {run} holds no frozen config.toml: not a block folder", file=sys.stderr)
        return 2
    cfg = load_config(run / "config.toml")
    names = ([f"{name}[{i}]" for name, n in STATE_LAYOUT for i in range(n)]
             if cfg.actor.env_id == ENV_ID else None)
    fps = cfg.cell.control_hz
    if fps != int(fps):
        print(f"hil export lerobot: LeRobot datasets have an integer fps; the cell runs at {fps} Hz", file=sys.stderr)
        return 2
    result = export_lerobot(run, Path(args.out), int(fps), names, progress=progress("episodes"))
    print(f"LeRobotDataset {result.out}: {result.episodes} episodes ({result.demo_episodes} demos, "
          f"{result.intervention_episodes} interventions), {result.frames} frames at {int(fps)} fps"
          + (f", cameras {', '.join(result.cameras)}" if result.cameras else ", no camera frames recorded")
          + f"\n  load it with LeRobotDataset(\"<any repo id>\", root=\"{result.out}\")")
    return 0


def add_export_commands(sub) -> None:
    export = sub.add_parser("export", help="a block's data in other tools' formats",
                            description="Write a finished block's data for tools outside hil.")
    esub = export.add_subparsers(dest="export_command", required=True, metavar="FORMAT")
    lr = esub.add_parser(
        "lerobot", help="demos and interventions as a LeRobotDataset (v3.0: parquet, meta/info.json)",
        description="Write DIR's demo episodes and each stretch of intervened training steps (the supervisor's "
                    "corrections) as a LeRobotDataset in format v3.0: data/ parquet with observation.state, "
                    "action (the action sent after the safety projection), next.reward, next.done, next.success, "
                    "complementary_info.is_intervention and, when the block recorded camera frames every step, "
                    "observation.images.<camera> as PNG; meta/info.json, tasks, episodes and stats. A LeRobot user "
                    "loads it with LeRobotDataset(repo_id, root=OUT) and trains on it. OUT must not exist.")
    lr.add_argument("run_dir", type=Path, metavar="DIR", help="a block folder (its frozen config, demos/, actors/)")
    lr.add_argument("out", type=Path, metavar="OUT", help="the dataset's folder, new")
    lr.set_defaults(handler=_export_lerobot)
