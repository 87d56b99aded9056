"""The promotion stages' evidence, read back from a block's raw records (README: "Experiment
card, report and verdict").

Stage A  replay: the reward recomputed from each training step's logged terms under the
         block's weights against the stored reward; the reward's success signal against
         the evaluator (confusion matrix, disagreement by phase); and the learner's
         persisted replay against the MCAP records: every recorded step is replayed with
         the same terminal and intervention flags and reward, and E-stop steps and
         quarantined episodes are absent.
Stage B  simulation regression: `hil.budgets.stage_b` (paired, per slice and stress factor).
Stage C  shadow (DIR/shadow/): the baseline acted, the candidate proposed; then the
         candidate itself ran under injected faults over a signed bus (late proposals,
         out-of-order checkpoints, a takeover, a rollback to the baseline), each judged from
         its own MCAP file (DIR/shadow/faults/<test>/), results in tests.json.
Also: the evidence manifest (SHA-256 of every record a verdict rests on), so a report
regenerated later says whether anything changed since the block.
"""

from __future__ import annotations

import bisect
import hashlib
import json
from collections import Counter
from pathlib import Path

import safetensors.numpy as stnp

from hil.codec import safetensors_metadata
from hil.config import RewardWeights
from hil.budgets.stage_b import STAGE_B_DIR
from hil.budgets.timeline import episode_topics
from hil.records import EPISODE_TOPIC, STEP_TOPIC

__all__ = ["replay_stage", "disagreement_gate", "misranking", "shadow_stage", "evidence_manifest", "changed_evidence",
           "STAGE_B_DIR", "SHADOW_DIR", "MANIFEST"]

SHADOW_DIR = Path("shadow")
MANIFEST = "evidence.sha256.json"
_EVIDENCE = ("eval/**/*.mcap", "eval-stages/**/*.mcap", "shadow/*", "shadow/faults/*/*.mcap", "actors/*/episodes/*.mcap", "arms/*/arm.json",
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


MIN_PHASE_STEPS = 50  # a phase with fewer steps gives no per-phase rate
MIN_EPISODES_EACH = 5  # successes and failures needed before the returns' order is judged


def misranking(returns: list[tuple[float, bool]]) -> float | None:
    """The share of (success, failure) episode pairs in which the failure's return is at least
    the success's (ties count half): 0 = the reward orders outcomes as the evaluator does,
    0.5 = no better than chance. None with fewer than MIN_EPISODES_EACH of either."""
    wins = sorted(r for r, ok in returns if ok)
    losses = [r for r, ok in returns if not ok]
    if len(wins) < MIN_EPISODES_EACH or len(losses) < MIN_EPISODES_EACH:
        return None
    bad = sum(bisect.bisect_right(wins, r) - 0.5 * (bisect.bisect_right(wins, r) - bisect.bisect_left(wins, r))
              for r in losses)
    return bad / (len(wins) * len(losses))


def _out_earning_phase(returns: dict[str, list[tuple[float, bool]]]) -> str:
    """The phase where failed episodes earn most above successful ones (mean reward per episode)."""
    def gap(rows):
        w, f = [r for r, ok in rows if ok], [r for r, ok in rows if not ok]
        return (sum(f) / len(f) - sum(w) / len(w)) if w and f else float("-inf")
    gaps = {p: gap(r) for p, r in returns.items() if p != "total"}
    best = max(gaps, key=gaps.get, default="")
    return best if best and gaps[best] > 0 else ""


def disagreement_gate(by_phase: dict[str, Counter], returns: dict[str, list[tuple[float, bool]]], th) -> dict:
    """Stage A's disagreement gate: the reward's success signal against the evaluator per step,
    overall (≤ th.max_reward_disagreement) and per phase (≤ th.max_phase_disagreement), and the
    order of episode returns, overall and by the reward a phase contributes (≤ th.max_return_misranking)."""
    steps = sum(c[True] + c[False] for c in by_phase.values())
    overall = sum(c[True] for c in by_phase.values()) / max(1, steps)
    phases = {p: c[True] / (c[True] + c[False]) for p, c in by_phase.items() if c[True] + c[False] >= MIN_PHASE_STEPS}
    order = misranking(returns.get("total", []))
    failures = []
    if steps and overall > th.max_reward_disagreement:
        failures.append(f"reward disagrees with the evaluator on {overall:.1%} of steps "
                        f"(≤ {th.max_reward_disagreement:.0%})")
    worst = max(phases, key=phases.get, default=None)
    if worst is not None and phases[worst] > th.max_phase_disagreement:
        failures.append(f"reward disagrees with the evaluator on {phases[worst]:.1%} of steps in phase {worst} "
                        f"(≤ {th.max_phase_disagreement:.0%})")
    if order is not None and order > th.max_return_misranking:
        gamed = _out_earning_phase(returns)
        failures.append(f"episode returns rank a failed episode at or above a successful one in {order:.0%} of pairs "
                        f"(≤ {th.max_return_misranking:.0%}): the reward pays for something other than success"
                        + (f", most in phase {gamed}" if gamed else ""))
    shown = (f"disagreement {overall:.1%} of {steps} steps (≤ {th.max_reward_disagreement:.0%}), worst phase "
             + (f"{worst} {phases[worst]:.1%} (≤ {th.max_phase_disagreement:.0%})" if worst else "none with enough steps")
             + "; return misranking " + (f"{order:.0%} of (success, failure) pairs (≤ {th.max_return_misranking:.0%})"
                                         if order is not None else "not judged (fewer than "
                                         f"{MIN_EPISODES_EACH} successes or failures)"))
    return {"pass": not failures if steps else None, "overall": overall, "by_phase": phases,
            "misranking": order, "failures": failures, "detail": "; ".join(failures) or shown}


def replay_stage(run_dir: Path, w: RewardWeights, th=None, sparse: bool = False,
                 sparse_threshold: float | None = None) -> dict:
    """Stage A over the training records under the block's reward weights `w` (its frozen
    config's `cell.reward`) and the card's thresholds `th` (`Thresholds`; default ones if None):
    `pass` when recomputation and masking agree exactly and the reward agrees with the evaluator.
    `sparse`: the block's reward was the classifier's decision alone (reward.sparse), recomputed
    as probability ≥ `sparse_threshold` (the classifier card's; None when the card is gone:
    then only 0 or 1, and the same decision for equal probabilities, are checked)."""
    from hil.budgets.card import Thresholds

    th = th or Thresholds()
    run_dir = Path(run_dir)
    replay = _replay_flags(run_dir)
    confusion = Counter()
    by_phase: dict[str, Counter] = {}
    returns: dict[str, list[tuple[float, bool]]] = {}
    reward_mismatch = mask_mismatch = recorded = estop_in_replay = quarantined_in_replay = 0
    for f in sorted(run_dir.glob("actors/*/episodes/*.mcap")):
        t = episode_topics(f)
        ep = (t.get(EPISODE_TOPIC) or [{}])[-1]
        earned: Counter = Counter()
        fired = False  # sparse: the classifier's first success ended the learner's episode
        for s in t.get(STEP_TOPIC, []):
            earned[s["phase"]] += s["reward"]
            earned["total"] += s["reward"]
            recorded += 1
            rt = s["reward_terms"]
            past_end = False
            if sparse:  # 1 at the classifier's first success, where the learner's episode ends; 0 elsewhere
                prob = s["classifier_prob"]
                decided = prob >= sparse_threshold if sparse_threshold is not None else s["reward"] > 0.5
                past_end, first = fired, bool(decided) and not fired
                fired = fired or first
                total, signal = float(first), bool(decided)
                # the recorded end of the learner's episode must be the recomputed one
                reward_mismatch += (bool(s.get("learner_terminal")) != first
                                    or bool(s.get("after_learner_end")) != past_end)
            elif "env" in rt:  # a stock env's own reward: nothing to recompute; replay must still match
                total, signal = rt["total"], bool(s["success"])
            else:
                total = (w.pose_progress * rt["pose_progress"] + w.depth_progress * rt["depth_progress"]
                         + w.success * rt["success"] - w.force * rt["force_penalty"] - w.jerk * rt["jerk_penalty"]
                         - w.outside * rt["outside"] - w.protective_stop * rt["protective_stop"])
                signal = rt["success"] > 0.5
            if not sparse and s["classifier_prob"] >= 0 and "env" not in rt:  # the classifier supplied the success part: its decision is the signal
                decided = round((s["reward"] - total) / w.success + rt["success"]) if w.success else 0
                signal, total = bool(decided), total + w.success * (decided - rt["success"])
            reward_mismatch += abs(total - s["reward"]) > 1e-4
            key = ("reward+" if signal else "reward−") + ("/evaluator+" if s["success"] else "/evaluator−")
            confusion[key] += 1
            by_phase.setdefault(s["phase"], Counter())[signal != s["success"]] += 1
            got = replay.get((s["actor"], s["episode"], s["step"]))
            if s["authority"] in ("estop", "hold"):
                estop_in_replay += got is not None
            elif ep.get("quarantined") or past_end:  # neither goes to replay
                quarantined_in_replay += got is not None
            elif (got is None or got[:2] != (s["terminated"] or bool(s.get("learner_terminal")), s["intervened"])
                  or abs(got[2] - s["reward"]) > 1e-4):
                mask_mismatch += 1
        if ep and not ep.get("quarantined") and not ep.get("intervention_steps"):  # the policy's own episodes
            for phase in earned:
                returns.setdefault(phase, []).append((float(earned[phase]), bool(ep["success"])))
    replayed = reward_mismatch == 0 and mask_mismatch == 0 and estop_in_replay == 0 and quarantined_in_replay == 0
    disagreement = {p: c[True] / max(1, c[True] + c[False]) for p, c in sorted(by_phase.items())}
    gate = disagreement_gate(by_phase, returns, th)
    ok = replayed and gate["pass"] is not False
    return {"pass": ok if recorded else None, "recorded_steps": recorded, "replay_rows": len(replay),
            "reward_recomputed_mismatches": reward_mismatch, "masking_mismatches": mask_mismatch,
            "estop_steps_in_replay": estop_in_replay, "quarantined_steps_in_replay": quarantined_in_replay,
            "confusion": dict(confusion), "disagreement_by_phase": disagreement, "disagreement": gate,
            "detail": "; ".join(gate["failures"]) + ("; " if gate["failures"] else "")
                      + f"{reward_mismatch} reward and {mask_mismatch} masking mismatches over {recorded} recorded "
                        f"steps (= 0 each); {gate['detail'] if not gate['failures'] else ''}".rstrip("; ")}


# -- Stage C ----------------------------------------------------------------------------------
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
    evaluation episodes), no stale proposal, and the candidate's four fault tests."""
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
                      f"(≤ +{max_increase:.0%}), {stale} stale; the candidate's fault tests "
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

