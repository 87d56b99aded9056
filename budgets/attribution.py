"""The attribution table (seed §5's ablation): one row per arm — the online RL candidate and
every cheaper route the card pre-registers — with evaluator success (95 %), the events the
ΔV ledger counts, cycle time, and each cost term, all against the same baseline on the
same evaluation seeds, scored blinded (`hil.budgets.report.blinded_evaluation`).

Each cheaper arm leaves DIR/arms/<name>/arm.json (`hil.app.arms`): its route, status, its
cost ledger and, for calibration, the probe's cycle time per episode amortized over the
calibration epoch. Its evaluation is DIR/eval/<name>/. An offline arm is also put through
the support audit (its states against the replay it learned from): one that fails it is
shown but never credited by the verdict. A row's cost is what the route
spends once (the C terms) plus any recurring cycle-time cost (a positive w_t·ΔT).
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

from hil.budgets.arms_card import DEFECT_CLASS
from hil.budgets.card import ExperimentCard
from hil.budgets.ledger import Costs, arm_events, delta_v
from hil.budgets.support import support_audit

__all__ = ["ARMS_DIR", "RL_ARM", "arm_records", "attribution", "route_cost"]

ARMS_DIR = "arms"
RL_ARM = "candidate"  # the online HIL candidate's evaluation folder


def arm_records(run_dir: Path) -> dict[str, dict]:
    """DIR/arms/<name>/arm.json by name (unreadable files are reported as failed arms)."""
    out = {}
    for f in sorted((Path(run_dir) / ARMS_DIR).glob("*/arm.json")):
        try:
            out[f.parent.name] = json.loads(f.read_text())
        except (OSError, ValueError) as exc:
            out[f.parent.name] = {"name": f.parent.name, "route": f.parent.name.split("-")[0], "status": "failed",
                                  "reason": f"unreadable arm record: {exc}"}
    return out


def route_cost(ledger: dict) -> float:
    """What a route costs in ΔV units: its one-time C terms plus a recurring cycle-time increase."""
    one_time = sum(-t["value"] for t in ledger["terms"] if t["symbol"].startswith("C_"))
    cycle = next(t["value"] for t in ledger["terms"] if t["symbol"] == "ΔT")
    return one_time + max(0.0, -cycle)


def _row(card: ExperimentCard, name: str, route: str, base: dict, stats: dict | None, costs: Costs | None,
         rec: dict) -> dict:
    row = {"arm": name, "route": route, "defect_class": DEFECT_CLASS.get(route, "—"), "status": rec.get("status", "ok"),
           "reason": rec.get("reason", ""), "details": rec.get("details", {}), "wall_s": rec.get("wall_s"),
           "env_steps": rec.get("env_steps", 0), "interventions_used": rec.get("interventions_used", 0)}
    if row["status"] != "ok" or stats is None or costs is None:
        if row["status"] == "ok":
            row.update(status="failed", reason="no evaluation episodes found")
        return row
    extra = float(rec.get("extra_cycle_s", 0.0))
    arm = {**stats, "mean_episode_s": stats["mean_episode_s"] + extra}
    ledger = delta_v(card, base, arm, costs)
    row.update(episodes=arm["episodes"], successes=arm["successes"], rate=arm["rate"], ci95=arm["ci95"],
               peak_force_events_per_episode=arm["peak_force_events_per_episode"],
               protective_stops_per_episode=arm["protective_stops_per_episode"], events_per_episode=arm_events(arm),
               cycle_s=arm["mean_episode_s"], extra_cycle_s=extra,
               cost_terms={t["symbol"]: -t["value"] for t in ledger["terms"] if t["symbol"].startswith("C_")},
               costs=asdict(costs), cost=route_cost(ledger), delta_v=ledger["total"], failure_classes=arm.get("failure_classes", {}))
    return row


def attribution(card: ExperimentCard, run_dir: Path, scored: dict, base: dict | None, rl_costs: Costs | None,
                rl_record: dict | None = None) -> dict | None:
    """Rows for the RL candidate and every cheaper arm, the best marked; None without a baseline."""
    if base is None:
        return None
    records = arm_records(run_dir)
    rows = []
    if RL_ARM in scored or rl_record is not None:
        rl = {"status": "ok", **(rl_record or {})}
        rows.append(_row(card, "online-rl", "online", base, scored.get(RL_ARM), rl_costs, rl))
    th = card.thresholds
    for name, rec in records.items():
        if rec.get("route", name) not in card.arms.run:
            continue  # only what the card pre-registered is compared
        costs = Costs(**rec["costs"]) if isinstance(rec.get("costs"), dict) else None
        row = _row(card, name, rec.get("route", name), base, scored.get(name), costs, rec)
        if row["route"] == "offline" and row["status"] == "ok":  # seed §3: no credit outside its data's support
            audit = support_audit(run_dir, th.support_radius_mm, th.support_radius_rad, th.support_radius_n,
                                  th.support_max_outside, arm=name)
            row["support"] = {"pass": audit["pass"], "detail": audit["detail"]}
        rows.append(row)
    ran = {r["route"] for r in rows}
    missing = [a for a in card.arms.run if a not in ran]
    for a in missing:
        rows.append({"arm": a, "route": a, "defect_class": DEFECT_CLASS.get(a, "—"), "status": "not run",
                     "reason": "pre-registered by the card but no record of it in this block", "details": {}})
    ok = [r for r in rows if r["status"] == "ok"]
    best = max(ok, key=lambda r: r["delta_v"])["arm"] if ok else None
    cheaper = [r for r in ok if r["route"] not in ("online", "residual-zero")]
    best_cheaper = max(cheaper, key=lambda r: (r["rate"], -r["cost"]))["arm"] if cheaper else None
    for r in rows:
        r["best"] = r["arm"] == best
    return {"rows": rows, "best": best, "best_cheaper": best_cheaper, "registered": list(card.arms.run),
            "non_inferiority_margin": card.arms.non_inferiority_margin,
            "cost_note": "cost = one-time C terms + any recurring cycle-time cost (w_t·ΔT > 0), in ΔV units"}
