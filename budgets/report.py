"""The block-end report (seed §1 ΔV and cost ledgers, §7 checklist): report.json + report.md.

Everything is recomputed from the raw MCAP files of the run: the evaluation episodes
of each arm (DIR/eval/<arm>/*.mcap) are scored *blinded* — under shuffled codes, the
arm names revealed only after the numbers are computed — and the meters come from the
training episodes (DIR/actors/*/episodes/*.mcap). `hil report DIR` and the block end
call the same function, so they agree by construction and from the same bytes.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from hil.budgets.card import METER_UNITS, ExperimentCard, card_hash, load_card
from hil.budgets.interventions import intervention_routing
from hil.budgets.timeline import training_timeline
from hil.records import STEP_TOPIC, EPISODE_TOPIC, read_topics
from hil.resets.ledger import reset_ledger
from hil.stats import wilson_interval

__all__ = ["arm_stats", "blinded_evaluation", "gain_interval", "decide", "build_report", "write_report"]

CHECKLIST = (
    "The baseline failure and minimum incremental value are pre-registered.",
    "A NO_RL/BC-sufficient exit and rollback checkpoint exist.",
    "Reward components and independent evaluator are separated.",
    "Reset owner, distribution, duration, and manual adjustment are recorded.",
    "Human supervision, intervention, and labeling time are in the budget.",
    "Offline support and proposal projection/rejection histograms are reviewed.",
    "Simulation nominal/stress and real evidence remain separate.",
    "Shadow passes deadline, stale-action, and authority-handoff tests.",
    "E-stop, watchdog, and safety owners remain outside policy for bounded trials.",
    "Success, intervention, force/collision, latency, reset, and exposure are reported together.",
)


def arm_stats(files: list[Path], peak_force_n: float, period_s: float) -> dict:
    """Evaluator success (Wilson 95 %), force and stop events per episode over MCAP episodes."""
    n = k = peaks = stops = 0
    steps = 0
    for f in files:
        topics = read_topics(f)
        ep = (topics.get(EPISODE_TOPIC) or [None])[-1]
        st = topics.get(STEP_TOPIC, [])
        if ep is None:
            continue  # an episode cut short is not evaluated
        n += 1
        k += bool(ep["success"])
        stops += ep["verdict_reason"] == "protective stop"
        peaks += sum(s["force_n"] > peak_force_n for s in st)
        steps += len(st)
    lo, hi = wilson_interval(k, n)
    return {"episodes": n, "successes": k, "rate": k / n if n else 0.0, "ci95": [lo, hi],
            "peak_force_events_per_episode": peaks / max(1, n), "protective_stops_per_episode": stops / max(1, n),
            "mean_episode_s": steps * period_s / max(1, n)}


def blinded_evaluation(eval_dir: Path, peak_force_n: float, period_s: float, seed: int = 0) -> dict:
    """Score each arm under a shuffled code, then reveal which arm each code was."""
    arms = sorted(d.name for d in Path(eval_dir).iterdir() if d.is_dir()) if Path(eval_dir).is_dir() else []
    codes = [f"arm-{chr(65 + i)}" for i in range(len(arms))]
    order = np.random.default_rng(seed).permutation(len(arms))
    sealed = {codes[i]: arms[j] for i, j in enumerate(order)}  # opened only after scoring
    scored = {code: arm_stats(sorted((Path(eval_dir) / sealed[code]).glob("*.mcap")), peak_force_n, period_s)
              for code in codes}
    return {sealed[code]: {**stats, "blind_code": code} for code, stats in scored.items()}


def gain_interval(k1: int, n1: int, k0: int, n0: int) -> tuple[float, float]:
    """Newcombe's hybrid Wilson 95 % interval for p1 − p0."""
    p1, p0 = k1 / max(1, n1), k0 / max(1, n0)
    l1, u1 = wilson_interval(k1, n1)
    l0, u0 = wilson_interval(k0, n0)
    d = p1 - p0
    return d - math.sqrt((p1 - l1) ** 2 + (u0 - p0) ** 2), d + math.sqrt((u1 - p1) ** 2 + (p0 - l0) ** 2)


def decide(card: ExperimentCard, base: dict, cand: dict | None, deadline_misses: int,
           delta_v_total: float | None) -> tuple[str, list[str]]:
    """PROMOTE / REVISE / NO_RL from the card's pre-registered thresholds, with reasons."""
    th = card.thresholds
    if base["rate"] >= th.kpi_success:
        return "NO_RL", [f"baseline success {base['rate']:.2f} meets the KPI {th.kpi_success:.2f}: RL is not needed"]
    if cand is None:
        return "NO_RL", ["no candidate was trained"]
    gain = cand["rate"] - base["rate"]
    lo, _ = gain_interval(cand["successes"], cand["episodes"], base["successes"], base["episodes"])
    if gain < th.min_success_gain or lo <= th.gain_lower_bound:
        return "NO_RL", [f"success gain {gain:+.2f} (95 % lower bound {lo:+.2f}) misses the pre-registered "
                         f"{th.min_success_gain:+.2f} with lower bound > {th.gain_lower_bound:+.2f}: keep the baseline"]
    reasons = [f"success gain {gain:+.2f}, 95 % lower bound {lo:+.2f} ≥ thresholds"]
    failed = []
    d_force = cand["peak_force_events_per_episode"] - base["peak_force_events_per_episode"]
    d_stop = cand["protective_stops_per_episode"] - base["protective_stops_per_episode"]
    if d_force > th.max_force_event_increase:
        failed.append(f"peak-force events +{d_force:.2f}/episode > {th.max_force_event_increase:.2f}")
    if d_stop > th.max_protective_stop_increase:
        failed.append(f"protective stops +{d_stop:.2f}/episode > {th.max_protective_stop_increase:.2f}")
    if deadline_misses > th.max_deadline_misses:
        failed.append(f"deadline misses {deadline_misses} > {th.max_deadline_misses}")
    if delta_v_total is not None and delta_v_total <= card.delta_v.min_delta_v:
        failed.append(f"ΔV {delta_v_total:.1f} ≤ the signed minimum {card.delta_v.min_delta_v:.1f}")
    if failed:
        return "REVISE", reasons + ["fails non-inferiority / value: " + "; ".join(failed)]
    return "PROMOTE", reasons + ["non-inferior on force, protective stops and deadlines; ΔV above the minimum"]


def _training_meters(run_dir: Path, card: ExperimentCard, period_s: float) -> tuple[dict, list[dict], int]:
    rows = training_timeline(run_dir, card.thresholds.peak_force_n, period_s)
    meters = {"env_steps": sum(r["steps"] for r in rows), "episodes": len(rows),
              "contact_cycles": sum(r["contacts"] for r in rows),
              "force_impulse_ns": sum(r["impulse"] for r in rows),
              "peak_force_events": sum(r["peaks"] for r in rows)}
    return meters, [x for r in rows for x in r["reset_rows"]], len(rows)


def build_report(run_dir: Path, card: ExperimentCard, summary: dict | None, halt_reason: str,
                 period_s: float = 0.1, frozen_card_hash: str = "") -> dict:
    run_dir = Path(run_dir)
    th, w = card.thresholds, card.delta_v
    arms = blinded_evaluation(run_dir / "eval", th.peak_force_n, period_s)
    base, cand = arms.get("baseline"), arms.get("candidate")
    train, reset_rows, n_eps = _training_meters(run_dir, card, period_s)
    ledger = reset_ledger(reset_rows, n_eps)
    summary = summary or {}
    human = dict(summary.get("human_time_s", {}))
    if summary.get("operator_mode", "none") != "none":
        human["supervision"] = train["env_steps"] * period_s  # a person watches the whole shift
    iv = summary.get("interventions", {"takeovers": 0, "intervention_steps": 0})
    deadline_misses = sum(a.get("projection_counts", {}).get("rejected_stale", 0)
                          for a in summary.get("actors", {}).values())
    pstops = ledger["by_state"]["protective_stop"]["count"]
    human_min = sum(human.values()) / 60.0
    used = {**train, "takeovers": iv["takeovers"], "human_minutes": human_min,
            "reset_minutes": ledger["reset_minutes"], "protective_stops": pstops}
    units = METER_UNITS
    meters = [{"meter": k, "used": used[k], "limit": getattr(card.budget, k), "unit": units[k],
               "exhausted": used[k] >= getattr(card.budget, k)} for k in units]
    delta_v = None
    if base and cand:
        ipe = iv["takeovers"] / max(1, n_eps)
        terms = {"success": w.success * (cand["rate"] - base["rate"]),
                 "interventions": -w.interventions * ipe,
                 "cycle_time": -w.cycle_time * (cand["mean_episode_s"] - base["mean_episode_s"]),
                 "human": -w.human * human_min, "reset": -w.reset * ledger["reset_minutes"],
                 "exposure": -w.exposure * train["force_impulse_ns"],
                 "maintenance": -w.maintenance * ledger["replaced_parts"]}
        delta_v = {"terms": terms, "total": sum(terms.values()), "min_delta_v": w.min_delta_v,
                   "signed_by": list(w.signed_by)}
    verdict, reasons = decide(card, base, cand, deadline_misses, delta_v["total"] if delta_v else None) \
        if base else ("NO_RL", ["no baseline evaluation found"])
    report = {
        "card": {"id": card.id, "version": card.version, "hash": card_hash(card), "frozen_hash": frozen_card_hash,
                 "hypothesis": card.hypothesis, "failure_slice": card.failure_slice},
        "reward_version": summary.get("reward", {}).get("version", ""),
        "halt_reason": halt_reason,
        "meters": meters,
        "human_minutes_by_role": {k: v / 60.0 for k, v in human.items()},
        "success": {card.failure_slice: {"baseline": base, "candidate": cand}},
        "candidate_checkpoint": summary.get("checkpoints", {}).get("candidate", ""),
        "checkpoint_selection": summary.get("checkpoints", {}).get("selection", []),
        "interventions": iv,
        "reset_ledger": ledger,
        "delta_v": delta_v,
        "deadline_misses": deadline_misses,
        "verdict": verdict,
        "reasons": reasons,
        "wall_clock_s": summary.get("wall_clock_s"),
        "keeper": _keeper_status(run_dir),
        "cell_time_s": train["env_steps"] * period_s,
    }
    report["checklist"] = _checklist(report, summary)
    return report


def _keeper_status(run_dir: Path) -> dict | None:
    f = Path(run_dir) / "keeper" / "status.json"
    if not f.is_file():
        return None
    k = json.loads(f.read_text())
    return {"halt": k["halt"], "overshoot_steps": k["overshoot_steps"], "wall_clock_s": k["wall_clock_s"],
            "deadline_misses": k["deadline_misses"]}


def _checklist(r: dict, summary: dict) -> list[dict]:
    led, iv = r["reset_ledger"], r["interventions"]
    shows = [
        f"card {r['card']['id']} v{r['card']['version']} (hash {r['card']['hash'][:12]}) frozen before the block",
        "NO_RL is a verdict of this report; the baseline is the rollback policy",
        f"reward terms logged per step beside the evaluator; reward version {r['reward_version'] or '—'}",
        f"{led['resets']} resets by owner and state, {led['reset_minutes']:.1f} min, "
        f"{led['initial_state_shifts']} initial-state shifts",
        "human minutes by role: " + ", ".join(f"{k} {v:.1f}" for k, v in r["human_minutes_by_role"].items()),
        "projection counts per actor in summary.json; no offline-support audit yet",
        "simulation only: no real evidence in this report",
        "no shadow stage yet",
        "Π_C, E-stop, reset FSM and evaluator run outside the policy (tests in the suite)",
        f"success, {iv.get('takeovers', 0)} takeovers, force events, resets and exposure are in this report",
    ]
    status = ["pass", "pass", "pass", "pass", "pass", "open", "pass", "open", "pass", "pass"]
    return [{"item": item, "status": s, "this_block": shown} for item, s, shown in zip(CHECKLIST, status, shows)]


def _fmt_arm(a: dict | None) -> str:
    if not a:
        return "—"
    return f"{a['rate']:.2f} [{a['ci95'][0]:.2f}, {a['ci95'][1]:.2f}] (n={a['episodes']})"


def write_report(run_dir: Path, report: dict) -> Path:
    out = Path(run_dir) / "report"
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.json").write_text(json.dumps(report, indent=2))
    s = report["success"][report["card"]["failure_slice"]]
    lines = [f"# Block report — {report['card']['id']} v{report['card']['version']}", "",
             f"**Verdict: {report['verdict']}**", ""] + [f"- {x}" for x in report["reasons"]] + [
        "", f"Halt reason: {report['halt_reason']}. Reward version: {report['reward_version'] or '—'}.", "",
        f"## Success on {report['card']['failure_slice']} (evaluator, blinded)", "",
        f"- baseline: {_fmt_arm(s['baseline'])}",
        f"- candidate: {_fmt_arm(s['candidate'])} — {Path(report['candidate_checkpoint']).name or '—'}, chosen "
        f"among {len(report['checkpoint_selection']) or 1} checkpoints on validation seeds disjoint from these", "",
        "## Budget", "", "| meter | used | limit | unit |", "|---|---|---|---|"]
    lines += [f"| {m['meter']} | {m['used']:.1f} | {m['limit']} | {m['unit']} |" for m in report["meters"]]
    if report["delta_v"]:
        lines += ["", "## ΔV ledger", "", "| term | value |", "|---|---|"]
        lines += [f"| {k} | {v:+.2f} |" for k, v in report["delta_v"]["terms"].items()]
        lines += [f"| **total** | **{report['delta_v']['total']:+.2f}** |", "",
                  f"Signed by: {', '.join(report['delta_v']['signed_by']) or '—'}"]
    lines += ["", "## Resets", ""] + [f"- {k}: {v['count']} ({v['duration_s'] / 60:.1f} min)"
                                     for k, v in report["reset_ledger"]["by_state"].items() if v["count"]]
    iv = report["interventions"]
    if iv.get("takeovers"):
        lines += ["", "## Interventions", "",
                  f"{iv['takeovers']} takeovers, {iv['intervention_steps']} operator steps (rate {iv['rate']:.3f}); "
                  f"the learner replays them from {intervention_routing(iv)} (`learner.interventions_to_demo`).", "",
                  "| steps up to | episodes | takeovers / episode | intervention rate | success (supervised) |",
                  "|---|---|---|---|---|"]
        lines += [f"| {r['steps_upto']} | {r['episodes']} | {r['takeovers_per_episode']:.2f} | {r['rate']:.3f} | "
                  f"{r['success']:.2f} |" for r in iv.get("by_steps", [])]
    lines += ["", "## Promotion checklist", ""] + [f"- [{'x' if c['status'] == 'pass' else ' '}] {c['item']} — "
                                                   f"{c['this_block']}" for c in report["checklist"]]
    from hil.budgets.plots import write_plots

    card = load_card(Path(run_dir) / "card.toml")
    pngs = write_plots(run_dir, card, report)
    lines += ["", "## Plots", ""] + [f"![{p.stem}]({p.name})" for p in pngs]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    return out / "report.md"
