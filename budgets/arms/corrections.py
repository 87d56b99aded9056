"""The cheaper arms' own corrections: the seeded person watches the approved baseline on seeds
of its own and takes over where it would (HG-DAgger's collection), without any online block.

The online block's interventions are the person's corrections of the *learning* policy, on
states its exploration reached: they exist only because the online block ran, so an arm that
learns from them is RL-dependent. A cheaper route collects its own instead, and is charged
for all of it: the person's watch of every episode (cell time), the automatic resets and the
force impulse. The folder is collected once per block (the dataset and offline arms share it,
and a lock keeps two arm workers from collecting it twice):

    OUT/arms/corrections/ep-*.mcap          every watched episode, operator steps marked
    OUT/arms/corrections/collection.json    episodes, steps, takeovers, operator steps, impulse
"""

from __future__ import annotations

import fcntl
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from hil.cell.layout import wrist_force_n
from hil.config import HilConfig
from hil.records import read_episode
from hil.seeds import seed_range

__all__ = ["CORRECTIONS_DIR", "collect_corrections", "correction_collection", "correction_rows"]

CORRECTIONS_DIR = "corrections"  # under OUT/arms/


def correction_collection(folder: Path) -> dict | None:
    """The collection record of a finished collection, or None."""
    f = Path(folder) / "collection.json"
    try:
        return json.loads(f.read_text()) if f.is_file() else None
    except (OSError, ValueError):
        return None


def collect_corrections(cfg: HilConfig, slice_name: str, episodes: int, folder: Path, seed: int = 0) -> dict:
    """`episodes` of the baseline (the nominal skill, residual zero) on the corrections seeds with
    the person watching; returns the collection record (reused when the folder already holds one)."""
    from hil.actors.evaluate import run_episodes
    from hil.budgets.arms.watched import WatchingPerson
    from hil.cell.protocol import cell_of

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # a second arm worker waits here, then reuses the record
        done = correction_collection(folder)
        if done is not None and done.get("episodes") == episodes and done.get("slice") == slice_name:
            return done
        run_cfg = replace(cfg, actor=replace(cfg.actor, mode="residual"))  # residual-zero over the block's base
        people: list[WatchingPerson] = []

        def with_person(env, loop):
            people.append(WatchingPerson(loop.id, cell_of(env), run_cfg, seed))
            return [people[-1]]

        records, _ = run_episodes(run_cfg, "", slice_name, episodes, seed_range("corrections").start, folder,
                                  with_person, name="corrections")
        period = 1.0 / cfg.cell.control_hz
        steps = operator = impulse = 0.0
        for f in sorted(folder.glob("*.mcap")):
            rows, _ = read_episode(f)
            steps += len(rows)
            operator += sum(s["authority"] == "operator" for s in rows)
            impulse += sum(wrist_force_n(np.asarray(s["next_obs"])) for s in rows) * period
        record = {"episodes": episodes, "slice": slice_name, "first_seed": seed_range("corrections").start,
                  "steps": int(steps), "operator_steps": int(operator),
                  "takeovers": people[0].takeovers if people else 0,
                  "episodes_with_takeovers": sum(1 for r in records if r.intervention_steps),
                  "successes": sum(r.success for r in records), "impulse_ns": float(impulse), "period_s": period}
        (folder / "collection.json").write_text(json.dumps(record, indent=1))
        return record


def correction_rows(folder: Path, cfg: HilConfig) -> dict[str, np.ndarray]:
    """The operator's steps of a collection as transitions in the learner's spaces (δa in
    residual mode); empty when the folder holds none."""
    from hil.learner.demos import load_demo_transitions

    files = sorted(Path(folder).glob("*.mcap"))
    if not files:
        return {}
    horizon = cfg.cell.max_episode_steps if cfg.actor.episode_clock else 0
    rows = load_demo_transitions(files, cfg.actor.mode, cfg.actor.residual_alpha, horizon,
                                 keep=lambda s: s["authority"] == "operator")
    return rows if len(rows["obs"]) else {}
