"""Stage B, simulation regression, as a paired design: baseline and candidate run the same
seeds on every other slice of the manifest and on the failure slice under each held-out
stress factor alone (`hil.cell.randomization.STRESS_FACTORS`), so a failure names its factor.

Per slice, the candidate − baseline success difference over the shared seeds gets the
Agresti–Min interval for matched pairs (half a pair added to each cell of the 2×2 table).
A slice is

    non-inferior   the interval's lower bound ≥ −margin
    worse          its upper bound < −margin
    underpowered   neither, at the card's episode cap; the report says what n would settle it

and the block runs each slice in batches until it is settled or capped (`settled`). The
stress gate needs every factor non-inferior; the regression gate every other slice.

DIR/eval-stages/B/<slice>/<arm>/ holds the episodes; the stress slices are
`<failure slice>-stress-<factor>`.
"""

from __future__ import annotations

import math
from pathlib import Path

from hil.budgets.timeline import episode_topics
from hil.records import EPISODE_TOPIC

__all__ = ["STAGE_B_DIR", "stress_folder", "paired_outcomes", "paired_difference", "settled", "regression_stage"]

STAGE_B_DIR = Path("eval-stages") / "B"
Z95 = 1.959964


def stress_folder(failure_slice: str, factor: str) -> str:
    return f"{failure_slice}-stress-{factor}"


def paired_outcomes(folder: Path) -> dict[str, dict[int, bool]]:
    """arm → {seed: evaluator success} from the closed episode records under folder/<arm>/."""
    out: dict[str, dict[int, bool]] = {}
    for arm in sorted(d for d in Path(folder).iterdir() if d.is_dir()) if Path(folder).is_dir() else []:
        rows = out.setdefault(arm.name, {})
        for f in sorted(arm.glob("*.mcap")):
            ep = (episode_topics(f).get(EPISODE_TOPIC) or [None])[-1]
            if ep is not None and ep.get("seed") is not None:
                rows[int(ep["seed"])] = bool(ep["success"])
    return out


def paired_difference(baseline: dict[int, bool], candidate: dict[int, bool], margin: float) -> dict:
    """The paired difference over the seeds both arms ran, its 95 % interval, and the n that
    would settle non-inferiority at this estimate."""
    seeds = sorted(set(baseline) & set(candidate))
    n = len(seeds)
    gained = sum(candidate[s] and not baseline[s] for s in seeds)  # candidate succeeded, baseline did not
    lost = sum(baseline[s] and not candidate[s] for s in seeds)
    lo, hi, half = _interval(gained, lost, n)
    d = (gained - lost) / n if n else 0.0
    status = "non-inferior" if lo >= -margin else "worse" if hi < -margin else "underpowered"
    return {"n": n, "gained": gained, "lost": lost, "difference": d, "ci95": [lo, hi], "half_width": half,
            "status": status, "n_needed": _n_needed(gained, lost, n, margin) if status == "underpowered" else None}


def _interval(gained: float, lost: float, n: float) -> tuple[float, float, float]:
    """Agresti–Min 95 % interval of the paired difference: half a pair added to each of the four cells."""
    n2 = n + 2.0
    p_gain, p_lost = (gained + 0.5) / n2, (lost + 0.5) / n2
    d_adj = p_gain - p_lost
    half = Z95 * math.sqrt(max(0.0, (p_gain + p_lost - d_adj ** 2) / n2))
    return max(-1.0, d_adj - half), min(1.0, d_adj + half), half


def _n_needed(gained: int, lost: int, n: int, margin: float, most: int = 20_000) -> int | None:
    """The pairs per arm at which, with the same discordance rates, the lower bound would clear
    −margin; None where it never would (the estimate itself is below −margin)."""
    if not n or (gained - lost) / n <= -margin:
        return None
    rate_gain, rate_lost = gained / n, lost / n
    for m in range(n + 1, most + 1):
        if _interval(rate_gain * m, rate_lost * m, m)[0] >= -margin:
            return m
    return None


def settled(folder: Path, margin: float) -> bool:
    """True once the slice's pairs settle it either way (the block then stops adding batches)."""
    arms = paired_outcomes(folder)
    if "baseline" not in arms or "candidate" not in arms:
        return False
    return paired_difference(arms["baseline"], arms["candidate"], margin)["status"] != "underpowered"


def _gate(rows: dict[str, dict], names: list[str], margin: float, what: str) -> dict:
    if not names:
        return {"pass": None, "detail": f"no {what} evaluation"}
    bad = [f"{n} {rows[n]['paired']['status']} (Δ {rows[n]['paired']['difference']:+.2f} "
           f"[{rows[n]['paired']['ci95'][0]:+.2f}, {rows[n]['paired']['ci95'][1]:+.2f}], n={rows[n]['paired']['n']}"
           + (f"; needs n ≈ {rows[n]['paired']['n_needed']} per arm" if rows[n]['paired']['n_needed'] else "")
           + (": non-inferiority cannot be shown at this estimate" if rows[n]["paired"]["status"] == "underpowered"
              and rows[n]["paired"]["n_needed"] is None else "") + ")"
           for n in names if rows[n]["paired"]["status"] != "non-inferior"]
    lows = ", ".join(f"{n} {rows[n]['paired']['ci95'][0]:+.2f} (n={rows[n]['paired']['n']})" for n in names)
    return {"pass": not bad,
            "detail": (f"{what}: paired candidate − baseline, 95 % lower bound ≥ −{margin:.2f} needed; "
                       + ("not shown on " + "; ".join(bad) if bad else f"shown on every one: {lows}"))}


def regression_stage(run_dir: Path, failure_slice: str, score, margin: float, stress_margin: float) -> dict:
    """Stage B's table and gates; `score(folder)` scores one slice's arms blinded."""
    root = Path(run_dir) / STAGE_B_DIR
    if not root.is_dir():
        return {"stress": {"pass": None, "detail": "Stage B did not run"},
                "regression": {"pass": None, "detail": "Stage B did not run"}, "slices": {}}
    rows = {}
    for d in sorted(p for p in root.iterdir() if p.is_dir()):
        arms, pairs = score(d), paired_outcomes(d)
        if not (arms.get("baseline") and arms.get("candidate")):
            continue
        stress = d.name.startswith(f"{failure_slice}-stress")
        paired = paired_difference(pairs.get("baseline", {}), pairs.get("candidate", {}),
                                   stress_margin if stress else margin)
        rows[d.name] = {"baseline": arms["baseline"], "candidate": arms["candidate"], "paired": paired,
                        "change": arms["candidate"]["rate"] - arms["baseline"]["rate"], "evidence": "simulation",
                        "factor": d.name.removeprefix(f"{failure_slice}-stress-") if stress else ""}
    stress = [n for n in rows if rows[n]["factor"]]
    others = [n for n in rows if not rows[n]["factor"]]
    return {"stress": _gate(rows, stress, stress_margin, f"held-out stress, one factor at a time on {failure_slice}"),
            "regression": _gate(rows, others, margin, "every other slice"), "slices": rows}
