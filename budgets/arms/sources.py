"""The arms' data contract: the sources an arm may learn from, their arrays, and what each
cost to collect, in the ledger's terms (`Costs`). An arm is charged for every source it uses.

    source             rows                                          collection cost
    demos              the nominal skill's demo episodes              their cell time and automatic resets
    prior              a pre-registered dataset the card names        what the card declares it cost
    baseline-          the person's steps while watching the          the person's watch of every episode,
      corrections      baseline on seeds of their own                 their resets and impulse
                       (`hil.budgets.arms.corrections`)
    interventions      the operator's steps of the online block       the supervision of the episodes they
                       (RL-dependent: corrections of the learning     came from (a person watched each
                       policy, on states its exploration reached)     whole), their resets and impulse
    online-replay      every transition the learner persisted         the whole online block (RL-dependent)
    baseline-rollouts  the baseline's evaluation episodes             never fitted: they are on evaluation seeds

Arrays: obs/next_obs (N, D) float32 in the learner's observation space, action (N, A) in
its action space (δa in residual mode), reward (N,), terminated (N,), intervened (N,) bool,
demo (N,) bool.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import safetensors.numpy as stnp

from hil.budgets.arms.routes import RL_DEPENDENT_SOURCES, SOURCES
from hil.budgets.ledger import Costs
from hil.codec import safetensors_metadata
from hil.config import HilConfig
from hil.learner.demos import demo_files, load_demo_transitions, sparse_demo_labels

__all__ = ["SOURCES", "RL_DEPENDENT_SOURCES", "COLLECTION_FILE", "load_sources", "replay_segments",
           "source_costs", "demo_collection"]

COLLECTION_FILE = "collection.json"  # beside recorded demos: every attempt's steps, kept or not
_KEYS = ("obs", "action", "reward", "next_obs", "terminated", "intervened")


def replay_segments(run_dir: Path) -> dict[str, np.ndarray]:
    """The learner's persisted replay (DIR/learner/replay/seg-*.safetensors); empty when none."""
    parts: dict[str, list] = {k: [] for k in _KEYS}
    for seg in sorted((Path(run_dir) / "learner" / "replay").glob("seg-*.safetensors")):
        data = seg.read_bytes()
        safetensors_metadata(data)  # a bounds-checked header before anything is used
        t = stnp.load(data)
        for k in _KEYS:
            parts[k].append(t[k])
    if not parts["obs"]:
        return {}
    return {k: np.concatenate(v) for k, v in parts.items()}


def _demo_folder(run_dir: Path, cfg: HilConfig) -> Path:
    return Path(cfg.block.demos) if cfg.block.demos else Path(run_dir) / "demos"


def _episode_rows(folder: Path, cfg: HilConfig) -> dict[str, np.ndarray]:
    if not folder.is_dir() or not any(folder.rglob("*.mcap")):
        return {}
    horizon = cfg.cell.max_episode_steps if cfg.actor.episode_clock else 0
    from hil.actors.build import demo_base_actions

    # Episodes the skill recorded: under an ACT base, the base along them is the checkpoint's; in a
    # sparse block, labeled by the classifier as the learner labels them.
    return load_demo_transitions(demo_files(folder), cfg.actor.mode, cfg.actor.residual_alpha, horizon,
                                 base_actions=demo_base_actions(cfg), labels=sparse_demo_labels(cfg, "arms"))


def _rows(demo_like: dict, replay: dict) -> dict[str, np.ndarray]:
    out = {}
    for k in ("obs", "action", "reward", "next_obs", "terminated"):
        out[k] = np.concatenate([np.asarray(a[k]).astype(np.float32) for a in (demo_like, replay) if a])
    n_demo, n_replay = (len(demo_like["obs"]) if demo_like else 0), (len(replay["obs"]) if replay else 0)
    out["intervened"] = np.concatenate([np.zeros(n_demo, bool), replay["intervened"].astype(bool) if replay
                                        else np.zeros(0, bool)])
    out["demo"] = np.concatenate([np.ones(n_demo, bool), np.zeros(n_replay, bool)])
    return out


def load_sources(run_dir: Path, cfg: HilConfig, sources: tuple[str, ...], prior: str = "",
                 corrections: Path | None = None) -> tuple[dict, list[dict]]:
    """The arrays of `sources` joined (demo-like rows first), and one use record per source
    (name, transitions). `corrections`: the folder of the baseline's watched episodes
    (`hil.budgets.arms.corrections`). ValueError on an unknown or forbidden source, or when
    nothing is there."""
    bad = [s for s in sources if s not in SOURCES]
    if bad:
        raise ValueError(f"unknown data source(s) {bad} (known: {', '.join(SOURCES)})")
    if "baseline-rollouts" in sources:
        raise ValueError("the baseline's rollouts are on evaluation seeds: no arm may fit on them")
    parts, uses = [], []
    if "demos" in sources:
        parts.append(_episode_rows(_demo_folder(run_dir, cfg), cfg))
        uses.append({"name": "demos", "transitions": len(parts[-1].get("obs", ()))})
    if "prior" in sources:
        parts.append(_episode_rows(Path(prior), cfg) if prior else {})
        uses.append({"name": "prior", "transitions": len(parts[-1].get("obs", ())), "path": prior})
    demo_like = {k: np.concatenate([p[k] for p in parts if p]) for k in ("obs", "action", "reward", "next_obs",
                                                                          "terminated")} if any(parts) else {}
    replay = replay_segments(run_dir) if {"interventions", "online-replay"} & set(sources) else {}
    if replay and "online-replay" not in sources:  # the operator's steps only
        hit = replay["intervened"].astype(bool)
        replay = {k: v[hit] for k, v in replay.items()}
    if "online-replay" in sources:
        uses.append({"name": "online-replay", "transitions": len(replay.get("obs", ())),
                     "intervened": int(replay["intervened"].sum()) if replay else 0})
    elif "interventions" in sources:
        uses.append({"name": "interventions", "transitions": len(replay.get("obs", ()))})
    replay = replay if replay and len(replay["obs"]) else {}
    if "baseline-corrections" in sources:
        from hil.budgets.arms.corrections import correction_rows

        own = correction_rows(corrections, cfg) if corrections is not None else {}
        uses.append({"name": "baseline-corrections", "transitions": len(own.get("obs", ()))})
        if own:
            own = {**{k: own[k] for k in ("obs", "action", "reward", "next_obs", "terminated")},
                   "intervened": np.ones(len(own["obs"]), bool)}
            replay = own if not replay else {k: np.concatenate([replay[k], own[k]]) for k in own}
    if not demo_like and not replay:
        raise ValueError(f"{run_dir}: no rows in the data sources {', '.join(sources)}")
    return _rows(demo_like, replay), uses


def demo_collection(folder: Path) -> dict | None:
    """What recording the demos took (`hil.actors.evaluate.record_demos` writes it), or None."""
    f = Path(folder) / COLLECTION_FILE
    try:
        return json.loads(f.read_text()) if f.is_file() else None
    except (OSError, ValueError):
        return None


def _zero() -> Costs:
    return Costs(0.0, 0.0, 0.0, 0.0, 0.0, 0)


def source_costs(name: str, run_dir: Path, cfg: HilConfig, period_s: float, timeline: list[dict],
                 online_costs: Costs | None, prior_plan=None) -> tuple[Costs, str]:
    """What collecting one source cost, and how that was counted. `timeline`: the block's
    training episodes (`hil.budgets.timeline.training_timeline`); `online_costs`: the online
    block's own costs (the online replay's price)."""
    if name == "demos":
        folder = _demo_folder(run_dir, cfg)
        rec = demo_collection(folder)
        if rec is None:
            files = sorted(folder.rglob("*.mcap")) if folder.is_dir() else []
            return _zero(), f"{len(files)} demo files with no collection record: not charged"
        cell_min = rec["steps"] * period_s / 60.0
        reset_min = rec["attempts"] * cfg.resets.auto_reset_s / 60.0
        return (replace(_zero(), cell_min=cell_min, reset_min=reset_min, impulse_ns=rec.get("impulse_ns", 0.0)),
                f"{rec['attempts']} attempts ({rec['kept']} kept), {rec['steps']} steps of cell time, "
                f"{rec['attempts']} automatic resets")
    if name == "baseline-corrections":
        from hil.budgets.arms.corrections import CORRECTIONS_DIR, correction_collection

        rec = correction_collection(Path(run_dir) / "arms" / CORRECTIONS_DIR)
        if rec is None:
            return _zero(), "no collection record: not charged"
        watched = rec["steps"] * period_s / 60.0
        return (replace(_zero(), supervision_min=watched, reset_min=rec["episodes"] * cfg.resets.auto_reset_s / 60.0,
                        impulse_ns=rec["impulse_ns"]),
                f"a person watched {rec['episodes']} baseline episodes ({watched:.1f} min) and took over "
                f"{rec['takeovers']} times ({rec['operator_steps']} steps), with their resets and impulse")
    if name == "interventions":
        rows = [r for r in timeline if r.get("takeovers", 0) or r.get("operator_steps", 0)]
        watched = sum(r["steps"] for r in rows) * period_s / 60.0
        return (replace(_zero(), supervision_min=watched, reset_min=sum(r.get("reset_s", 0.0) for r in rows) / 60.0,
                        impulse_ns=sum(r.get("impulse", 0.0) for r in rows)),
                f"a person watched the {len(rows)} training episodes they came from ({watched:.1f} min), "
                "with their resets and impulse")
    if name == "online-replay":
        if online_costs is None:
            return _zero(), "the online block's costs are unknown (no candidate): not charged"
        return replace(online_costs, compute_min=0.0), "the whole online block: supervision, resets, exposure, parts"
    if name == "prior":
        human = prior_plan.human_min if prior_plan else 0.0
        cell = prior_plan.cell_min if prior_plan else 0.0
        return replace(_zero(), correction_min=human, cell_min=cell), "as the card declares its collection"
    return _zero(), "not a fitting source"
