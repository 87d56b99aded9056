"""The offline-support audit: does the candidate act where its data is?

Replay (the learner's persisted segments) and the candidate's evaluation states are
sliced by skill phase, intervention state, clearance bin and calibration-error size. A
candidate state is inside support when a replay state of the same phase lies within
`support_radius_mm` laterally and in depth, `support_radius_rad` in yaw and
`support_radius_n` in wrist force — each axis in its own physical unit, never one
Euclidean distance over everything. The gate: the fraction outside stays under
`support_max_outside`. Action ranges and densities, intervention coverage, coverage of
failure precursors (the last steps of failed episodes) and projection/rejection
histograms are reported beside it.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

from hil.cell.layout import FORCE, STATE_DIM, TCP_IN_FIXTURE
from hil.budgets.timeline import episode_topics
from hil.budgets.arms.sources import replay_segments
from hil.records import EPISODE_TOPIC, STEP_TOPIC
from hil.residual import PHASES, phase_index

__all__ = ["support_audit", "physical_features"]

_AXES = ("dx_mm", "dy_mm", "dz_mm", "dyaw_rad", "force_n")
PRECURSOR_STEPS = 10  # the last steps of a failed episode


def physical_features(states: np.ndarray) -> np.ndarray:
    """(N, STATE_DIM) states → (N, 5): dx, dy, dz in mm in the fixture frame, dyaw rad, |F| N."""
    rel = states[:, TCP_IN_FIXTURE]
    force = np.linalg.norm(states[:, FORCE], axis=1)
    return np.column_stack([rel[:, :3] * 1000.0, rel[:, 3], force]).astype(np.float64)


def _phase_of(obs: np.ndarray) -> np.ndarray:
    """Phase index per replay row from the residual's one-hot (−1 where there is none)."""
    if obs.shape[1] < STATE_DIM + 4 + len(PHASES):
        return np.full(len(obs), -1)
    one_hot = obs[:, STATE_DIM + 4: STATE_DIM + 4 + len(PHASES)]
    return np.where(one_hot.max(1) > 0.5, one_hot.argmax(1), -1)


def _candidate(run_dir: Path, arm: str) -> dict:
    rows = {"state": [], "phase": [], "action": [], "flags": Counter(), "precursor": [], "bin": [], "calib_mm": []}
    for f in sorted((Path(run_dir) / "eval" / arm).glob("*.mcap")):
        t = episode_topics(f)
        steps, ep = t.get(STEP_TOPIC, []), (t.get(EPISODE_TOPIC) or [None])[-1]
        if ep is None:
            continue
        params = ep.get("params", {})
        calib = 1000.0 * float(np.linalg.norm(params.get("calibration_error", [0.0, 0.0])[:2]))
        for i, s in enumerate(steps):
            rows["state"].append(s["obs"][:STATE_DIM])
            rows["phase"].append(phase_index(s["phase"]))
            rows["action"].append(s["policy_action"])
            rows["flags"].update(s["projection_flags"])
            rows["precursor"].append(not ep["success"] and i >= len(steps) - PRECURSOR_STEPS)
            rows["bin"].append(f"{1000 * params.get('clearance', 0.0):.1f} mm")
            rows["calib_mm"].append(calib)
    return rows


def _nearest(cand: np.ndarray, replay: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """Per candidate row: the per-axis distance to its nearest replay row under the scaled
    max-norm (each axis divided by its radius); shape (N, 5), in physical units. torch's
    cdist (p = ∞) picks the same rows as the plain (N, M, 5) search, 16x faster."""
    import torch

    out = np.full(cand.shape, np.inf)
    if len(replay) == 0:
        return out
    r = torch.from_numpy((replay / radius).astype(np.float32))
    step = 512  # rows per chunk: the (step, M) float32 block stays under ~100 MB at M = 50 k
    for i in range(0, len(cand), step):
        c = torch.from_numpy((cand[i:i + step] / radius).astype(np.float32))
        j = torch.cdist(c, r, p=float("inf")).argmin(1).numpy()
        out[i:i + step] = np.abs(cand[i:i + step] - replay[j])
    return out


def support_audit(run_dir: Path, radius_mm: float, radius_rad: float, radius_n: float, max_outside: float,
                  arm: str = "candidate", replay: dict | None = None) -> dict:
    """The audit table and its gate for an evaluated arm (DIR/eval/<arm>/, the RL candidate by
    default; the offline arms too, against `replay`: the rows they learned from, in
    `hil.budgets.arms.sources` arrays); `pass` is None when there is no replay or no evaluation."""
    replay, cand = (replay_segments(run_dir) if replay is None else replay), _candidate(run_dir, arm)
    if not replay or not cand["state"]:
        return {"pass": None, "detail": "no replay segments or no candidate evaluation to audit"}
    radius = np.array([radius_mm, radius_mm, radius_mm, radius_rad, radius_n])
    r_feat, r_phase = physical_features(replay["obs"][:, :STATE_DIM]), _phase_of(replay["obs"])
    c_feat, c_phase = physical_features(np.asarray(cand["state"], np.float32)), np.asarray(cand["phase"])
    dist = np.full(c_feat.shape, np.inf)
    by_phase = {}
    for p in sorted(set(c_phase.tolist()) | set(r_phase.tolist())):
        cm, rm = c_phase == p, (r_phase == p) if (r_phase >= 0).any() else np.ones(len(r_phase), bool)
        dist[cm] = _nearest(c_feat[cm], r_feat[rm], radius)
        inside = (dist[cm] <= radius).all(1)
        name = PHASES[p] if 0 <= p < len(PHASES) else "none"
        by_phase[name] = {
            "replay_rows": int(rm.sum()), "candidate_rows": int(cm.sum()),
            "outside_fraction": float(1 - inside.mean()) if cm.any() else 0.0,
            "replay_intervened_fraction": float(replay["intervened"][rm].mean()) if rm.any() else 0.0,
            "nn_distance_p95": {a: float(np.percentile(dist[cm][:, k], 95)) if cm.any() and rm.any() else None
                                for k, a in enumerate(_AXES)},
            "replay_action_range": _ranges(replay["action"][rm]), "candidate_action_range": _ranges(
                np.asarray(cand["action"], np.float32)[cm])}
    inside_all = (dist <= radius).all(1)
    precursor = np.asarray(cand["precursor"])
    outside = float(1 - inside_all.mean())
    return {
        "pass": outside <= max_outside, "outside_fraction": outside, "max_outside": max_outside,
        "radius": dict(zip(_AXES, radius.tolist())), "by_phase": by_phase,
        "by_bin": _fraction_by(cand["bin"], inside_all),
        "by_calibration_error": _fraction_by([f"{'≤' if c <= 1.0 else '>'} 1 mm" for c in cand["calib_mm"]], inside_all),
        "failure_precursors_inside": float(inside_all[precursor].mean()) if precursor.any() else None,
        "candidate_projection_flags": dict(cand["flags"]), "candidate_steps": len(inside_all),
        "replay_rows": int(len(r_feat)),
        "detail": f"{outside:.1%} of {len(inside_all)} candidate states outside replay support (≤ {max_outside:.0%})"}


def _ranges(actions: np.ndarray) -> list[list[float]] | None:
    if len(actions) == 0:
        return None
    return [[float(actions[:, k].min()), float(actions[:, k].max())] for k in range(actions.shape[1])]


def _fraction_by(keys: list[str], inside: np.ndarray) -> dict:
    out = {}
    for key in sorted(set(keys)):
        m = np.array([k == key for k in keys])
        out[key] = {"states": int(m.sum()), "outside_fraction": float(1 - inside[m].mean())}
    return out

