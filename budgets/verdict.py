"""The verdict from a block's evidence: PROMOTE / REVISE / NO_RL, with its
reasons and, for REVISE, what the next block should change.

NO_RL  the baseline meets the KPI; the card cannot pay for RL even at best (feasibility);
       a competent cheaper arm (calibration, tuning, dataset correction, offline refinement
       on data that exist without the online block) meets the KPI — every such arm is listed
       and the card's `arms.pick` rule (lowest cost) names one — or comes within the
       non-inferiority margin of the RL candidate at a lower cost; the reason names the arm
       and the defect class its evidence supports. An arm of a cheaper route that costs more
       than the RL candidate here (a probe every cycle pays its cycle time each quarter) is not
       cheaper: it is judged on ΔV beside RL, not on success alone. Coverage cannot
       support the comparison; the gain over the baseline, or over the best cheaper arm,
       misses the pre-registered threshold; or ΔV ≤ the signed minimum, over the baseline
       or over the best cheaper arm's ΔV (the benefit is smaller than the cost).
REVISE a cheaper arm failed its competence check, so RL cannot be credited over it (the
       attribution is incomplete: fix the arm); or the gain and ΔV hold but a gate fails or
       a stage could not run: named, with the change.
PROMOTE every gate passes; it means "to the bounded-trial card", never to hardware.
"""

from __future__ import annotations

from hil.budgets.chunk_diagnosis import no_rl_reason

from dataclasses import dataclass, field

from hil import ENV_ID
from hil.budgets.card import ExperimentCard
from hil.stats import gain_interval

__all__ = ["Evidence", "decide", "decide_with_cause", "GATES", "RL_ROW"]

RL_ROW = "online-rl"  # the attribution table's row of the RL candidate

# gate → what the next block should change when it fails
GATES = {
    "force": "bound the residual in contact (smaller α in insert/search) or raise the force penalty: a new reward version",
    "stops": "bound the residual in contact, or lower the impedance target clip; check the protective-stop class",
    "deadlines": "repair the interface (latency, stale actions) before any retraining",
    "stage_a": "freeze the reward and rerun its challenge set: the reward disagrees with the evaluator or replay is mis-masked",
    "stress": "identify, then widen the randomization toward the held-out stress range",
    "regression": "restrict α to the failure slice's phases or train on the other slices too: another slice got worse",
    "support": "collect corrections near the candidate's states, or shrink the residual bound: it acts outside its data",
    "shadow": "shrink the residual bound: its proposals keep hitting Π_C or a shadow test failed",
    "arms": "rerun the cheaper arms that failed or did not run (named): RL is credited only beside them; "
            "a residual-zero mismatch means the rollback path is broken",
}


@dataclass(frozen=True)
class Evidence:
    base: dict | None  # arm stats of the baseline on the failure slice (None: not evaluated)
    cand: dict | None
    ledger: dict | None  # budgets.ledger.delta_v
    feasibility: dict | None
    deadline_misses: int = 0
    train_steps: int = 0
    planned_steps: int = 0
    tampered: tuple[str, ...] = ()  # evidence files whose hash changed since the block
    gates: dict = field(default_factory=dict)  # gate name → {"pass": bool, "detail": str}; absent = not run
    arms: dict | None = None  # budgets.attribution.attribution (the cheaper arms beside the RL candidate)
    diagnosis: dict | None = None  # budgets.chunk_diagnosis: an ACT baseline's horizon and semantics probes


def _is_cheaper(r: dict) -> bool:
    """A cheaper alternative: a route the table marks so, on data that exist without the online block."""
    return r.get("cheaper", r["route"] not in ("online", "residual-zero")) and not r.get("rl_dependent", False)


def _competent(r: dict) -> bool:
    return (r.get("competence") or {}).get("pass", True) is not False


def _cheaper(card: ExperimentCard, arms: dict | None) -> list[dict]:
    """Competent cheaper arms that ran, were evaluated on the full evaluation set and, for
    offline refinement, stay inside their data's support."""
    rows = (arms or {}).get("rows", [])
    return [r for r in rows if r["status"] == "ok" and _is_cheaper(r) and _competent(r)
            and r["episodes"] >= card.eval_episodes and (r.get("support") or {}).get("pass") is not False]


def _incompetent(arms: dict | None) -> list[dict]:
    return [r for r in (arms or {}).get("rows", []) if r["status"] == "ok" and _is_cheaper(r) and not _competent(r)]


def _names(r: dict) -> str:
    d = r["defect_class"]
    return f"the cheaper arm {r['arm']} ({r['route']}; " + (f"{d})" if d.startswith("none") else f"points to a {d} defect)")


def _no_rl(why: str) -> tuple[str, list[str], list[str]]:
    return "NO_RL", [why], []


def decide(card: ExperimentCard, ev: Evidence) -> tuple[str, list[str], list[str]]:
    """(verdict, reasons, changes for the next block)."""
    return decide_with_cause(card, ev)[:3]


def decide_with_cause(card: ExperimentCard, ev: Evidence) -> tuple[str, list[str], list[str], str | None]:
    """(verdict, reasons, changes, the table row the verdict rests on: an arm, the RL row, or None
    where the evidence is the baseline's or the block's own)."""
    verdict, reasons, changes, *cause = _decide(card, ev)
    return verdict, reasons, changes, (cause[0] if cause else None)


def _decide(card: ExperimentCard, ev: Evidence) -> tuple:
    th = card.thresholds
    if ev.tampered:
        return _no_rl(f"evidence changed after the block ({len(ev.tampered)} files, e.g. {ev.tampered[0]}): "
                      "a tampered block supports no decision")
    if ev.base is None:
        return _no_rl("no baseline evaluation found")
    if ev.base["rate"] >= th.kpi_success:
        return _no_rl(f"baseline success {ev.base['rate']:.2f} meets the KPI {th.kpi_success:.2f}: RL is not needed")
    diagnosed = no_rl_reason(ev.diagnosis)
    if diagnosed:
        return _no_rl(diagnosed)
    if ev.feasibility is not None and not ev.feasibility["feasible"]:
        return _no_rl(f"infeasible before training: the best ΔV the card allows is "
                      f"{ev.feasibility['best_delta_v']:.1f} ≤ the signed minimum {ev.feasibility['min_delta_v']:.1f}")
    cheaper = _cheaper(card, ev.arms)
    rl = next((r for r in (ev.arms or {}).get("rows", []) if r["route"] == "online" and r["status"] == "ok"), None)
    dearer = [r for r in cheaper if rl is not None and r["cost"] > rl["cost"]]  # ΔV judges these, below
    affordable = [r for r in cheaper if r not in dearer]
    meeting = sorted((r for r in affordable if r["rate"] >= th.kpi_success), key=lambda r: (r["cost"], -r["rate"]))
    if meeting:
        r = meeting[0]
        also = (f" ({len(meeting)} cheaper arms meet it: " + ", ".join(f"{m['arm']} {m['rate']:.2f} at {m['cost']:.1f}"
                                                                      for m in meeting)
                + f"; the card's rule {card.arms.pick} picks {r['arm']})") if len(meeting) > 1 else ""
        return (*_no_rl(f"{_names(r)} meets the KPI: success {r['rate']:.2f} ≥ {th.kpi_success:.2f} at a cost of "
                        f"{r['cost']:.1f} {card.delta_v.unit}{also}: fix that, RL is not needed"), r["arm"])
    if ev.cand is None:
        return _no_rl("no candidate was trained")
    short = [f"{name} {arm['episodes']} < {card.eval_episodes}" for name, arm in (("baseline", ev.base),
                                                                                ("candidate", ev.cand))
             if arm["episodes"] < card.eval_episodes]
    if ev.planned_steps and ev.train_steps < th.min_training_coverage * ev.planned_steps:
        short.append(f"training reached {ev.train_steps} of {ev.planned_steps} planned steps "
                     f"(< {th.min_training_coverage:.0%})")
    if short:
        return _no_rl("coverage cannot support the comparison: " + "; ".join(short))
    margin = card.arms.non_inferiority_margin
    for r in sorted(affordable, key=lambda r: r["cost"]):
        if rl is not None and r["rate"] >= ev.cand["rate"] - margin and r["cost"] < rl["cost"]:
            return (*_no_rl(f"{_names(r)} matches the RL candidate within the margin {margin:.2f}: success "
                            f"{r['rate']:.2f} against {ev.cand['rate']:.2f}, at a cost of {r['cost']:.1f} against "
                            f"{rl['cost']:.1f} {card.delta_v.unit}"), r["arm"])
    gain = ev.cand["rate"] - ev.base["rate"]
    lo, _ = gain_interval(ev.cand["successes"], ev.cand["episodes"], ev.base["successes"], ev.base["episodes"])
    if gain < th.min_success_gain or lo <= th.gain_lower_bound:
        return (*_no_rl(f"success gain {gain:+.2f} (95 % lower bound {lo:+.2f}) misses the pre-registered "
                        f"{th.min_success_gain:+.2f} with lower bound > {th.gain_lower_bound:+.2f}: keep the baseline"),
                RL_ROW)
    verdict, reasons, *rest = _against_the_arms(card, ev, affordable, cheaper, gain, lo)
    dear = [f"{r['arm']} {r['rate']:.2f} at a cost of {r['cost']:.1f} against the RL candidate's {rl['cost']:.1f}"
            for r in dearer]
    if dear:
        reasons = reasons + ["judged on ΔV, not success, since they cost more than RL here: " + "; ".join(dear)]
    return (verdict, reasons, *rest)


def _against_the_arms(card: ExperimentCard, ev: Evidence, cheaper: list[dict], every_cheaper: list[dict],
                      gain: float, lo: float) -> tuple:
    """Once RL beats the baseline: every cheaper arm competent, RL beating the best of those that cost
    less in success, RL's ΔV above every one's, the gates."""
    th = card.thresholds
    broken = _incompetent(ev.arms)
    if broken:
        r = broken[0]
        return ("REVISE", [f"the attribution is incomplete: {r['arm']} ({r['route']}) is incompetent: "
                           f"{r['competence']['figure']}; RL cannot be credited over an arm that was not a competent "
                           "attempt at its route"] + [f"also incompetent: {b['arm']}: {b['competence']['figure']}"
                                                      for b in broken[1:]],
                [f"arms: fix the {b['arm']} arm until it passes its competence check, then rerun it" for b in broken],
                r["arm"])
    if cheaper:
        best = max(cheaper, key=lambda r: (r["rate"], -r["cost"]))
        g = ev.cand["rate"] - best["rate"]
        lo_b, _ = gain_interval(ev.cand["successes"], ev.cand["episodes"], best["successes"], best["episodes"])
        if g < th.min_success_gain or lo_b <= th.gain_lower_bound:
            return (*_no_rl(f"the RL candidate does not beat {_names(best)}: gain {g:+.2f} (95 % lower bound "
                            f"{lo_b:+.2f}) misses {th.min_success_gain:+.2f} with lower bound > "
                            f"{th.gain_lower_bound:+.2f}"), best["arm"])
    if ev.ledger is not None and ev.ledger["total"] <= card.delta_v.min_delta_v:
        return (*_no_rl(f"ΔV {ev.ledger['total']:.1f} {card.delta_v.unit} ≤ the signed minimum "
                        f"{card.delta_v.min_delta_v:.1f}: the benefit is smaller than the cost"), RL_ROW)
    if ev.ledger is not None and every_cheaper:
        best_v = max(every_cheaper, key=lambda r: r["delta_v"])
        inc = ev.ledger["total"] - best_v["delta_v"]
        if inc <= card.delta_v.min_delta_v:
            return (*_no_rl(f"ΔV over {_names(best_v)} is {inc:+.1f} {card.delta_v.unit} ≤ the signed minimum "
                            f"{card.delta_v.min_delta_v:.1f}: RL adds less than it costs beside that arm"), best_v["arm"])
    reasons = [f"success gain {gain:+.2f}, 95 % lower bound {lo:+.2f} ≥ thresholds"
               + (f"; ΔV {ev.ledger['total']:+.1f} {card.delta_v.unit} > {card.delta_v.min_delta_v:.1f}"
                  if ev.ledger else "")]
    gates = dict(ev.gates)
    gates.setdefault("deadlines", {"pass": ev.deadline_misses <= th.max_deadline_misses,
                                   "detail": f"deadline misses {ev.deadline_misses} (≤ {th.max_deadline_misses})"})
    failed = [g for g in GATES if g in gates and not gates[g]["pass"]]
    missing = [g for g in GATES if g not in gates]
    if failed or missing:
        reasons += [f"fails {g}: {gates[g]['detail']}" for g in failed]
        if card.env_id != ENV_ID:  # a stock env: the cell's stages cannot run, so nothing is promoted
            reasons += [f"{', '.join(missing)}: not applicable to {card.env_id} — a stock env's block is evidence "
                        "about learning, never a promotion"]
            return "REVISE", reasons, [f"{g}: {GATES[g]}" for g in failed] + [
                "to promote, run the method on the insertion cell under its own card"], RL_ROW
        reasons += [f"{g} did not run: no evidence, so no promotion" for g in missing]
        return "REVISE", reasons, [f"{g}: {GATES[g]}" for g in failed + missing], RL_ROW
    return "PROMOTE", reasons + ["every gate passes: promote to the bounded-trial card (trial-card.toml, "
                                 "unsigned); no hardware command runs"], [], RL_ROW
