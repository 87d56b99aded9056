"""Competence checks: before an arm's result counts, it shows that it was a competent attempt
at its route (the table of routes says which check). Each check gives a figure, its bound
and pass/fail; an arm that fails one is "incompetent: <figure>", and the verdict neither
says NO_RL on its evidence nor credits RL over it (REVISE: fix the arm).

    residual-zero  its steps equal the baseline's, bit for bit
    calibration    the probe's mean residual error on training seeds ≤ the card's bound (and the
                   part probe's turn error, where the card runs it every cycle)
    tuning         the best score gained ≤ flat_tolerance in the last generation (flattened)
    dataset        demo and actor observations agree in every field; BC on the demos alone
                   reaches the baseline's success less the margin, on the failure slice and on
                   nominal (competence seeds)
    offline        success ≥ matched BC (same data, same split) less the margin; the critic's
                   loss over the last fifth within flat_tolerance of the fifth before

Everything is read from the block's files (the arm record, its evaluations), so `hil report`
regenerates it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["competence", "flattened"]


def _check(name: str, ok: bool, figure: str, bound: str) -> dict:
    return {"name": name, "pass": bool(ok), "figure": figure, "bound": bound}


def flattened(curve: list[float], tolerance: float) -> tuple[bool, float]:
    """The relative change between the mean of the last fifth of a curve and the fifth before."""
    c = np.asarray(curve, float)
    k = max(1, len(c) // 5)
    if len(c) < 2 * k or len(c) < 2:
        return False, float("inf")
    last, before = c[-k:].mean(), c[-2 * k:-k].mean()
    change = abs(last - before) / max(abs(before), 1e-6)
    return bool(change <= tolerance), float(change)


def _dataset(card, rec: dict, score) -> list[dict]:
    d, margin = rec.get("details", {}), card.arms.non_inferiority_margin
    agree = d.get("observation_agreement") or {}
    bad = {k: v for k, v in agree.get("mismatched_rows", {}).items() if v}
    checks = [_check("demo and actor observations agree", agree.get("agree", False),
                     f"{agree.get('rows', 0)} rows of {agree.get('episodes', 0)} demo episodes"
                     + (", mismatched: " + ", ".join(f"{k} {v}" for k, v in bad.items()) if bad else ", every field equal"),
                     "0 mismatched rows")]
    for slice_name, ev in (d.get("demos_only") or {}).get("evaluations", {}).items():
        scored = score(ev["folder"])
        src, bc = scored.get("source"), scored.get("demos-only")
        if src is None or bc is None:
            checks.append(_check(f"demos-only BC reproduces the baseline on {slice_name}", False,
                                 "its evaluation files are missing", ""))
            continue
        checks.append(_check(f"demos-only BC reproduces the baseline on {slice_name}",
                             bc["rate"] >= src["rate"] - margin,
                             f"{bc['rate']:.2f} against the baseline's {src['rate']:.2f} (n = {bc['episodes']})",
                             f"≥ baseline − {margin:.2f}"))
    if len(checks) == 1:
        why = (d.get("demos_only") or {}).get("skipped", "no demos-only evaluation recorded")
        checks.append(_check("demos-only BC reproduces the baseline", False, why, ""))
    return checks


def _offline(card, rec: dict, row_rate: float | None, run_dir: Path, score) -> list[dict]:
    d, margin = rec.get("details", {}), card.arms.non_inferiority_margin
    plan = card.arms.offline_replay if rec.get("route") == "offline-replay" else card.arms.offline
    matched = d.get("matched_bc") or {}
    folder = Path(matched.get("eval", ""))
    bc = score(str(folder.parent)).get(folder.name) if matched else None
    if bc is None or row_rate is None:
        checks = [_check("not below matched BC", False, "matched BC or the arm was not evaluated", "")]
    else:
        checks = [_check("not below matched BC", row_rate >= bc["rate"] - margin,
                         f"{row_rate:.2f} against matched BC's {bc['rate']:.2f} on the same data and split",
                         f"≥ BC − {margin:.2f}")]
    ok, change = flattened(d.get("loss_curve", []), plan.flat_tolerance)
    checks.append(_check("the critic's loss curve has flattened", ok,
                         f"last fifth {change:+.0%} against the fifth before over {d.get('steps', 0)} steps"
                         if np.isfinite(change) else "no loss curve recorded", f"≤ {plan.flat_tolerance:.0%}"))
    return checks


def competence(card, rec: dict, row_rate: float | None, run_dir: Path, score) -> dict:
    """{"pass": bool, "checks": [...], "figure": the first failing check's figure}. `score(folder)`
    scores every arm folder under DIR/folder (blinded) and returns {name: stats}."""
    route, d = rec.get("route", ""), rec.get("details", {})
    if route == "residual-zero":
        checks = [_check("reproduces the baseline bit for bit", d.get("identical_to_baseline", False),
                         f"{d.get('episodes_compared', 0)} episodes compared, "
                         f"{d.get('differing', len(d.get('differing_episodes', [])))} differ"
                         + (f", {d['excluded']} left out where Π_C held a late action on one side"
                            if d.get("excluded") else ""), "0 differ, at most half left out")]
    elif route == "calibration":
        bound = card.arms.calibration.max_validation_error_mm
        err = d.get("validation_error_after_mm", float("inf"))
        checks = [_check("the probe recovers the pose on training seeds", err <= bound,
                         f"mean error after the probe {err:.3f} mm over {d.get('validation_probes', 0)} probes",
                         f"≤ {bound:.2f} mm")]
        if d.get("part_probe"):
            yaw_bound = card.arms.calibration.max_validation_part_yaw_rad
            yaw = d.get("validation_part_yaw_after_rad", float("inf"))
            checks.append(_check("the part probe recovers the part's turn on training seeds", yaw <= yaw_bound,
                                 f"mean turn error after the part probe {yaw:.4f} rad over "
                                 f"{d.get('validation_probes', 0)} probes", f"≤ {yaw_bound:.3f} rad"))
    elif route == "tuning":
        curve = d.get("best_by_generation", [])
        tol = card.arms.tuning.flat_tolerance
        gain = curve[-1] - curve[-2] if len(curve) >= 2 else float("inf")
        checks = [_check("the best score by generation has flattened", gain <= tol,
                         ("best by generation " + ", ".join(f"{v:.3f}" for v in curve) + f": last gain {gain:+.3f}")
                         if curve else "no search curve recorded", f"≤ {tol:.3f}")]
    elif route == "dataset":
        checks = _dataset(card, rec, score)
    elif route.startswith("offline"):
        checks = _offline(card, rec, row_rate, run_dir, score)
    else:
        checks = []
    failing = [c for c in checks if not c["pass"]]
    return {"pass": bool(checks) and not failing, "checks": checks,
            "figure": (f"{failing[0]['name']}: {failing[0]['figure']}" if failing else "")}
