"""The false-positive challenge set (`hil reward challenge`), generated from the cell.

Categories (negatives give the false-positive rate, positives the true-positive rate):

    held_out      fresh rollouts, ordinary frames (both)
    partial       the peg in the hole, several mm short of success (negatives)
    near_miss     the peg at the fixture-top height beside the hole (negatives)
    reset         first frames of episodes (negatives)
    camera_shift  both cameras moved by up to ±15 mm (both)
    lighting      light intensity ×0.45–0.6 or ×1.5–1.8 (both)
    occlusion     a 20×20 grey patch on one camera (both)

A classifier is admitted only if every category's false-positive rate is within its
limit (`RewardConfig.limits`) and the held-out true-positive rate is at least
`limits.min_tpr`. The verdict is written next to the classifier (`.challenge.json`)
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
from hil.rewards.classifier import RewardCNN, file_sha256
from hil.rewards.frames import CAMERA_SHIFT_MM, CATEGORIES, FrameSet, camera_shift, collect_frames

__all__ = ["CHALLENGE_CATEGORIES", "build_challenge_set", "run_challenge", "admission", "AdmissionError", "write_verdict"]

CHALLENGE_CATEGORIES = ("held_out", "partial", "near_miss", "reset", "camera_shift", "lighting", "occlusion")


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
                      categories=CHALLENGE_CATEGORIES)]
    for k, (name, fn) in enumerate(_VARIANTS.items()):
        fs = collect_frames(cfg, ("nominal", "tight"), max(2, episodes // 2), seed=seed + 1 + k, every=2,
                            variant=fn, progress=progress)
        parts.append(FrameSet(fs.images, fs.label, np.full(len(fs), CHALLENGE_CATEGORIES.index(name), np.uint8),
                              fs.episode + 1000 * (k + 1), fs.step, fs.depth_m, categories=CHALLENGE_CATEGORIES))
    return FrameSet.concat(parts)


def run_challenge(model: RewardCNN, threshold: float, data: FrameSet, limits: ChallengeLimits) -> dict:
    """Per-category FPR / TPR at `threshold`, each against its limit; `admitted` when all pass."""
    p = np.concatenate([model.probability(data.images[i:i + 256]) for i in range(0, len(data), 256)])
    table = {}
    for i, name in enumerate(CHALLENGE_CATEGORIES):
        m = data.category == i
        pos, neg = m & (data.label == 1), m & (data.label == 0)
        fpr = float((p[neg] >= threshold).mean()) if neg.any() else 0.0
        tpr = float((p[pos] >= threshold).mean()) if pos.any() else None
        limit = getattr(limits, name)
        ok = fpr <= limit and (name != "held_out" or (tpr is not None and tpr >= limits.min_tpr))
        table[name] = {"negatives": int(neg.sum()), "positives": int(pos.sum()), "fpr": fpr, "tpr": tpr,
                       "fpr_limit": limit, "pass": ok}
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
