"""The promotion stages' evidence, read back from a block's raw records (seed §7).

Stage A  replay: the reward recomputed from each training step's logged terms under the
         block's weights against the stored reward; the reward's success signal against
         the evaluator (confusion matrix, disagreement by phase); and the learner's
         persisted replay against the MCAP records: every recorded step is replayed with
         the same terminal and intervention flags and reward, and E-stop steps and
         quarantined episodes are absent.
Stage B  simulation regression (DIR/eval-stages/B/<slice>/<arm>/): held-out stress on
         the failure slice and every other slice, scored blinded per slice.
Stage C  shadow (DIR/shadow/): the baseline acted, the candidate proposed; the
         deterministic stale / reorder / hand-off / rollback tests are in tests.json.
Also: the evidence manifest (SHA-256 of every record a verdict rests on), so a report
regenerated later says whether anything changed since the block.
"""

from __future__ import annotations

import hashlib
import json
from collections import Counter
from pathlib import Path

import safetensors.numpy as stnp

from hil.codec import safetensors_metadata
from hil.config import RewardWeights
from hil.budgets.timeline import episode_topics
from hil.records import EPISODE_TOPIC, STEP_TOPIC

__all__ = ["replay_stage", "regression_stage", "shadow_stage", "evidence_manifest", "changed_evidence",
           "STAGE_B_DIR", "SHADOW_DIR", "MANIFEST"]

STAGE_B_DIR = Path("eval-stages") / "B"
SHADOW_DIR = Path("shadow")
MANIFEST = "evidence.sha256.json"
_EVIDENCE = ("eval/**/*.mcap", "eval-stages/**/*.mcap", "shadow/*", "actors/*/episodes/*.mcap", "arms/*/arm.json",
             "arms/*/*.safetensors",
             "learner/replay/*.safetensors", "card.toml", "config.toml", "summary.json", "keeper/status.json")


# -- Stage A ----------------------------------------------------------------------------------------
def _replay_flags(run_dir: Path) -> dict[tuple[str, int, int], tuple[bool, bool, float]]:
    """(actor, episode, step) → (terminated, intervened, reward) of every persisted transition.
    (Truncation is not stored: the learner bootstraps through it, as it should.)"""
    out = {}
    for seg in sorted((run_dir / "learner" / "replay").glob("seg-*.safetensors")):
        data = seg.read_bytes()
        names = json.loads(safetensors_metadata(data)["actors"])
        t = stnp.load(data)
        for a, e, s, term, iv, r in zip(t["actor_index"], t["episode"], t["step"], t["terminated"],
                                        t["intervened"], t["reward"]):
            out[(names[int(a)], int(e), int(s))] = (bool(term), bool(iv), float(r))
    return out


def replay_stage(run_dir: Path, w: RewardWeights) -> dict:
    """Stage A over the training records under the block's reward weights `w` (its frozen
    config's `cell.reward`); `pass` when recomputation and masking agree exactly."""
    run_dir = Path(run_dir)
    replay = _replay_flags(run_dir)
    confusion = Counter()
    by_phase: dict[str, Counter] = {}
    reward_mismatch = mask_mismatch = recorded = estop_in_replay = quarantined_in_replay = 0
    for f in sorted(run_dir.glob("actors/*/episodes/*.mcap")):
        t = episode_topics(f)
        ep = (t.get(EPISODE_TOPIC) or [{}])[-1]
        for s in t.get(STEP_TOPIC, []):
            recorded += 1
            rt = s["reward_terms"]
            if "env" in rt:  # a stock env's own reward: nothing to recompute; replay must still match
                total, signal = rt["total"], bool(s["success"])
            else:
                total = (w.pose_progress * rt["pose_progress"] + w.depth_progress * rt["depth_progress"]
                         + w.success * rt["success"] - w.force * rt["force_penalty"] - w.jerk * rt["jerk_penalty"]
                         - w.outside * rt["outside"] - w.protective_stop * rt["protective_stop"])
                signal = rt["success"] > 0.5
            if s["classifier_prob"] >= 0 and "env" not in rt:  # the classifier supplied the success part: its decision is the signal
                decided = round((s["reward"] - total) / w.success + rt["success"]) if w.success else 0
                signal, total = bool(decided), total + w.success * (decided - rt["success"])
            reward_mismatch += abs(total - s["reward"]) > 1e-4
            key = ("reward+" if signal else "reward−") + ("/evaluator+" if s["success"] else "/evaluator−")
            confusion[key] += 1
            by_phase.setdefault(s["phase"], Counter())[signal != s["success"]] += 1
            got = replay.get((s["actor"], s["episode"], s["step"]))
            if s["authority"] in ("estop", "hold"):
                estop_in_replay += got is not None
            elif ep.get("quarantined"):
                quarantined_in_replay += got is not None
            elif got is None or got[:2] != (s["terminated"], s["intervened"]) or abs(got[2] - s["reward"]) > 1e-4:
                mask_mismatch += 1
    ok = reward_mismatch == 0 and mask_mismatch == 0 and estop_in_replay == 0 and quarantined_in_replay == 0
    disagreement = {p: c[True] / max(1, c[True] + c[False]) for p, c in sorted(by_phase.items())}
    return {"pass": ok if recorded else None, "recorded_steps": recorded, "replay_rows": len(replay),
            "reward_recomputed_mismatches": reward_mismatch, "masking_mismatches": mask_mismatch,
            "estop_steps_in_replay": estop_in_replay, "quarantined_steps_in_replay": quarantined_in_replay,
            "confusion": dict(confusion), "disagreement_by_phase": disagreement,
            "detail":
                f"{reward_mismatch} reward and {mask_mismatch} masking mismatches over {recorded} recorded steps; "
                f"reward/evaluator disagreement {sum(c[True] for c in by_phase.values()) / max(1, recorded):.3f}"}


# -- Stage B and C ----------------------------------------------------------------------------------
def regression_stage(run_dir: Path, failure_slice: str, score, margin: float, stress_margin: float) -> dict:
    """Stage B's table and gates; `score(folder)` scores one slice's arms blinded."""
    root = Path(run_dir) / STAGE_B_DIR
    if not root.is_dir():
        return {"stress": {"pass": None, "detail": "Stage B did not run"},
                "regression": {"pass": None, "detail": "Stage B did not run"}, "slices": {}}
    slices = {d.name: score(d) for d in sorted(root.iterdir()) if d.is_dir()}
    rows, worse = {}, []
    for name, arms in slices.items():
        b, c = arms.get("baseline"), arms.get("candidate")
        if not (b and c):
            continue
        rows[name] = {"baseline": b, "candidate": c, "change": c["rate"] - b["rate"], "evidence": "simulation"}
        if name != f"{failure_slice}-stress" and c["rate"] < b["rate"] - margin:
            worse.append(f"{name} {b['rate']:.2f} → {c['rate']:.2f}")
    stress = rows.get(f"{failure_slice}-stress")
    stress_gate = ({"pass": None, "detail": "no stress evaluation"} if stress is None else
                   {"pass": stress["candidate"]["rate"] >= stress["baseline"]["rate"] - stress_margin,
                    "detail": f"under held-out stress {stress['baseline']['rate']:.2f} → "
                              f"{stress['candidate']['rate']:.2f} (margin {stress_margin:.2f})"})
    others = [n for n in rows if n != f"{failure_slice}-stress"]
    regression_gate = {"pass": not worse if others else None,
                       "detail": ("worse beyond the margin on " + ", ".join(worse)) if worse else
                       f"non-inferior within {margin:.2f} on {', '.join(others) or 'no slice'}"}
    return {"stress": stress_gate, "regression": regression_gate, "slices": rows}


# Π_C flags that mean a limit was hit (not the routine box clip and rate limit of every motion)
LIMIT_FLAGS = frozenset({"workspace", "joint_margin", "joint_speed", "protective_stop", "rejected_shape",
                         "rejected_nonfinite", "rejected_stale"})


def _limit_rate(files: list[Path]) -> tuple[int, int, int]:
    """(steps, steps with a limit hit, stale rejections) over MCAP episodes."""
    steps = limited = stale = 0
    for f in files:
        for s in episode_topics(f).get(STEP_TOPIC, []):
            steps += 1
            limited += bool(LIMIT_FLAGS & set(s["projection_flags"]))
            stale += "rejected_stale" in s["projection_flags"]
    return steps, limited, stale


def shadow_stage(run_dir: Path, max_increase: float) -> dict:
    """Stage C's gate: the candidate's limit hits in shadow against the baseline's own (its
    evaluation episodes), no stale proposal, and the four deterministic tests."""
    root = Path(run_dir) / SHADOW_DIR
    tests_file = root / "tests.json"
    if not tests_file.is_file():
        return {"pass": None, "detail": "Stage C did not run"}
    tests = json.loads(tests_file.read_text())
    steps, limited, stale = _limit_rate(sorted(root.glob("*.mcap")))
    b_steps, b_limited, _ = _limit_rate(sorted((Path(run_dir) / "eval" / "baseline").glob("*.mcap")))
    frac, base_frac = limited / max(1, steps), b_limited / max(1, b_steps)
    failed = [name for name, t in tests.items() if not t["pass"]]
    ok = steps > 0 and frac <= base_frac + max_increase and stale == 0 and not failed
    return {"pass": ok, "steps": steps, "limit_fraction": frac, "baseline_limit_fraction": base_frac,
            "stale_proposals": stale, "tests": tests,
            "detail": f"limits hit by {frac:.1%} of {steps} shadow proposals against the baseline's own {base_frac:.1%} "
                      f"(≤ +{max_increase:.0%}), {stale} stale; tests "
                      + (("failed: " + ", ".join(failed)) if failed else "all pass")}


# -- the evidence manifest --------------------------------------------------------------------------
def evidence_manifest(run_dir: Path) -> dict[str, str]:
    run_dir = Path(run_dir)
    files = sorted({p for pattern in _EVIDENCE for p in run_dir.glob(pattern) if p.is_file()})
    return {str(p.relative_to(run_dir)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


def changed_evidence(run_dir: Path) -> tuple[str, ...]:
    """Files whose hash differs from (or that are missing since) the block's manifest."""
    f = Path(run_dir) / MANIFEST
    if not f.is_file():
        return ()
    then, now = json.loads(f.read_text()), evidence_manifest(run_dir)
    return tuple(sorted(k for k in then if now.get(k) != then[k]) + sorted(k for k in now if k not in then))

