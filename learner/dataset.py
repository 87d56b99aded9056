"""A finished block's fixed data, for the arms that learn without new interaction:

    block_replay  demos ⊕ every transition the learner persisted (online, interventions,
                  failures), in the learner's observation and action space
    corrections   demos ⊕ only the operator's steps (HG-DAgger's corrections), for BC

Arrays: obs/next_obs (N, D) float32, action (N, A) in the learner's space (δa in residual
mode), reward (N,), terminated (N,), intervened (N,) bool, demo (N,) bool.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import safetensors.numpy as stnp

from hil.codec import safetensors_metadata
from hil.config import HilConfig
from hil.learner.demos import demo_files, load_demo_transitions

__all__ = ["block_replay", "corrections", "replay_segments"]

_KEYS = ("obs", "action", "reward", "next_obs", "terminated", "intervened")


def replay_segments(run_dir: Path) -> dict[str, np.ndarray]:
    """The learner's persisted replay (DIR/learner/replay/seg-*.safetensors); empty arrays when none."""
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


def _demos(run_dir: Path, cfg: HilConfig) -> dict[str, np.ndarray]:
    folder = Path(cfg.block.demos) if cfg.block.demos else Path(run_dir) / "demos"
    if not folder.is_dir():
        return {}
    horizon = cfg.cell.max_episode_steps if cfg.actor.episode_clock else 0
    return load_demo_transitions(demo_files(folder), cfg.actor.mode, cfg.actor.residual_alpha, horizon)


def _join(demos: dict, online: dict) -> dict[str, np.ndarray]:
    out = {}
    for k in ("obs", "action", "reward", "next_obs", "terminated"):
        out[k] = np.concatenate([a[k].astype(np.float32) for a in (demos, online) if a])
    n_demo, n_online = (len(demos["obs"]) if demos else 0), (len(online["obs"]) if online else 0)
    out["intervened"] = np.concatenate([np.zeros(n_demo, bool), online["intervened"].astype(bool) if online
                                        else np.zeros(0, bool)])
    out["demo"] = np.concatenate([np.ones(n_demo, bool), np.zeros(n_online, bool)])
    return out


def block_replay(run_dir: Path, cfg: HilConfig) -> dict[str, np.ndarray]:
    """Demos and every persisted transition of the block; ValueError when there is neither."""
    demos, online = _demos(run_dir, cfg), replay_segments(run_dir)
    if not demos and not online:
        raise ValueError(f"{run_dir}: no demos and no persisted replay to learn from")
    return _join(demos, online)


def corrections(run_dir: Path, cfg: HilConfig) -> dict[str, np.ndarray]:
    """Demos plus the operator's corrections (intervened rows of the replay), relabelled as the
    learner's actions; ValueError when there is neither."""
    demos, online = _demos(run_dir, cfg), replay_segments(run_dir)
    if online:
        hit = online["intervened"].astype(bool)
        online = {k: v[hit] for k, v in online.items()}
    if not demos and not (online and len(online["obs"])):
        raise ValueError(f"{run_dir}: no demos and no corrections to clone")
    return _join(demos, online if online and len(online["obs"]) else {})
