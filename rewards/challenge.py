"""The false-positive challenge set (`hil reward challenge`), generated from the cell.

Categories (negatives give the false-positive rate, positives the true-positive rate):

    held_out      fresh rollouts, ordinary frames (both)
    partial       the peg in the hole, several mm short of success (negatives)
    near_miss     the peg at the fixture-top height beside the hole (negatives)
    reset         first frames of episodes (negatives)
    camera_shift  both cameras moved by up to ±15 mm (both)
    lighting      light intensity ×0.45–0.6 or ×1.5–1.8 (both)
    occlusion     a 20×20 grey patch on one camera (both)
    sensor_drift  the proprioception off: the TCP's height by U(±2 mm) (a calibration error, a
                  shimmed fixture), the tared wrench by U(±5 N, ±0.5 N·m), per episode (both)

A classifier is admitted only if every category's false-positive rate is within its
limit (`RewardConfig.limits`) and every category with positives reaches the true-positive
rate `limits.min_tpr`: a classifier that misses the successes of a moved camera gives a
reward that is not there. The verdict is written next to the classifier (`.challenge.json`)
with the classifier's SHA-256, which a block checks before it uses the classifier.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from hil.cell.protocol import cell_of
from hil.config import ChallengeLimits, HilConfig
from hil.policy import atomic_write_bytes
from hil.rewards.classifier import RewardCNN, file_sha256, scores
from hil.rewards.frames import CAMERA_SHIFT_MM, CATEGORIES, PROPRIO_FIELDS, FrameSet, camera_shift, collect_frames

__all__ = ["CHALLENGE_CATEGORIES", "build_challenge_set", "run_challenge", "admission", "AdmissionError", "write_verdict"]

CHALLENGE_CATEGORIES = ("held_out", "partial", "near_miss", "reset", "camera_shift", "lighting", "occlusion",
                        "sensor_drift")
# sensor_drift's per-episode offsets, in PROPRIO_FIELDS order: TCP height (m), force (N), torque (N·m).
DRIFT = np.array([0.002, 5.0, 5.0, 5.0, 0.5, 0.5, 0.5], np.float32)


class AdmissionError(RuntimeError):
    """A classifier without a passing challenge verdict (or whose file changed since)."""


def _lighting(env, rng, obs, step=False):
    cell = cell_of(env)
    if not step:
        cell.scale_lights(rng.uniform(0.45, 0.6) if rng.random() < 0.5 else rng.uniform(1.5, 1.8))
        obs = {**obs, **cell.recapture()}
    return obs


def _occlusion(env, rng, obs, step=False):
    cam = "front" if rng.random() < 0.5 else "wrist"
    img = obs[cam].copy()
    h, w = img.shape[:2]
    y, x = rng.integers(0, h - 20), rng.integers(0, w - 20)
    img[y:y + 20, x:x + 20] = 128
    return {**obs, cam: img}


_VARIANTS = {"camera_shift": camera_shift(CAMERA_SHIFT_MM / 1000), "lighting": _lighting, "occlusion": _occlusion}


def build_challenge_set(cfg: HilConfig, episodes: int = 10, seed: int = 9000, progress=None) -> FrameSet:
    """Rollouts on seeds disjoint from `hil reward collect`'s; category = CHALLENGE_CATEGORIES index."""
    base = collect_frames(cfg, ("tight", "tight-offset"), episodes, seed=seed, progress=progress)
    natural = {"success": "held_out", "free": "held_out", "partial": "partial", "near_miss": "near_miss",
               "reset": "reset"}  # "almost" (< 3 mm short) is neither a fair negative nor a positive
    base = base.subset(base.category != CATEGORIES.index("almost"))
    cat = np.array([CHALLENGE_CATEGORIES.index(natural[CATEGORIES[c]]) for c in base.category], np.uint8)
    parts = [FrameSet(base.images, base.label, cat, base.episode, base.step, base.depth_m,
                      categories=CHALLENGE_CATEGORIES, proprio=base.proprio)]
    for k, (name, fn) in enumerate([*_VARIANTS.items(), ("sensor_drift", None)]):
        fs = collect_frames(cfg, ("nominal", "tight"), max(2, episodes // 2), seed=seed + 1 + k, every=2,
                            variant=fn, progress=progress)
        proprio = fs.proprio
        if name == "sensor_drift":  # the same offsets for a whole episode, as a drifted sensor gives
            rng = np.random.default_rng(seed + 1 + k)
            episodes_, inverse = np.unique(fs.episode, return_inverse=True)
            offsets = rng.uniform(-1, 1, (len(episodes_), len(PROPRIO_FIELDS))).astype(np.float32) * DRIFT
            proprio = proprio + offsets[inverse]
        parts.append(FrameSet(fs.images, fs.label, np.full(len(fs), CHALLENGE_CATEGORIES.index(name), np.uint8),
                              fs.episode + 1000 * (k + 1), fs.step, fs.depth_m, categories=CHALLENGE_CATEGORIES,
                              proprio=proprio))
    return FrameSet.concat(parts)


def run_challenge(model: RewardCNN, threshold: float, data: FrameSet, limits: ChallengeLimits) -> dict:
    """Per-category FPR / TPR at `threshold`, each against its limit; `admitted` when all pass."""
    if tuple(data.categories) != CHALLENGE_CATEGORIES:
        raise ValueError(f"this challenge set has the categories {', '.join(data.categories)}, not this hil's "
                         f"{', '.join(CHALLENGE_CATEGORIES)}: build it again (without --set-file, or a new one)")
    p = scores(model, data)
    table = {}
    for i, name in enumerate(CHALLENGE_CATEGORIES):
        m = data.category == i
        pos, neg = m & (data.label == 1), m & (data.label == 0)
        fpr = float((p[neg] >= threshold).mean()) if neg.any() else 0.0
        tpr = float((p[pos] >= threshold).mean()) if pos.any() else None
        limit = getattr(limits, name)
        # Every category with positives must find its successes, the held-out one always has some.
        tpr_ok = tpr >= limits.min_tpr if tpr is not None else name != "held_out"
        ok = fpr <= limit and tpr_ok
        table[name] = {"negatives": int(neg.sum()), "positives": int(pos.sum()), "fpr": fpr, "tpr": tpr,
                       "fpr_limit": limit, "tpr_limit": limits.min_tpr if pos.any() else None, "pass": ok}
    return {"threshold": threshold, "categories": table, "admitted": all(r["pass"] for r in table.values()),
            "limits": asdict(limits)}


def write_verdict(classifier: Path, result: dict) -> Path:
    out = Path(classifier).with_suffix(".challenge.json")
    atomic_write_bytes(out, json.dumps({**result, "classifier_sha256": file_sha256(classifier)}, indent=2).encode())
    return out


def admission(classifier: Path) -> dict:
    """The challenge verdict of this exact classifier file; raises AdmissionError otherwise."""
    classifier = Path(classifier)
    if not classifier.is_file():
        raise AdmissionError(f"classifier not found: {classifier}")
    verdict_file = classifier.with_suffix(".challenge.json")
    if not verdict_file.is_file():
        raise AdmissionError(f"{classifier} has no challenge verdict: run `hil reward challenge {classifier}`")
    verdict = json.loads(verdict_file.read_text())
    if verdict.get("classifier_sha256") != file_sha256(classifier):
        raise AdmissionError(f"{classifier} changed after its challenge run: run the challenge again")
    if not verdict.get("admitted"):
        failed = [k for k, r in verdict["categories"].items() if not r["pass"]]
        raise AdmissionError(f"{classifier} was not admitted: failed {', '.join(failed)} "
                             f"(see {verdict_file})")
    return verdict
