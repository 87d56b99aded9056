"""The attribution table: one row per arm — the online RL candidate and every route the card
pre-registers — with evaluator success (95 %), the events the ΔV ledger counts (the person's
takeovers per episode from the supervised evaluation among them), cycle time, and each cost
term, all against the same baseline on the same evaluation seeds, scored blinded.

Each arm leaves DIR/arms/<name>/arm.json (`hil.budgets.arms.runners`). A row is charged its
route's own costs, the collection cost of every data source it used
(`hil.budgets.arms.sources`) and the route's recurring maintenance (card
`arms.maintenance`); it carries its competence check (`hil.budgets.arms.competence`), its
defect class as its data support it, and whether it is RL-dependent (it used the online
block's replay: never a cheaper alternative). An offline arm is also put through the support
audit: one that fails it is shown but never credited. A row's cost is what the route spends
once (the C terms) plus any recurring cycle-time cost (a positive w_t·ΔT). The ★ is set by
the report on the row the verdict names (`mark_deciding`).
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

from hil.budgets.arms.competence import competence
from hil.budgets.arms.routes import ONLINE, RL_DEPENDENT_SOURCES, ROUTES, defect_class
from hil.budgets.arms.runners import ARMS_DIR
from hil.budgets.card import ExperimentCard
from hil.budgets.ledger import Costs, arm_events, costs_of, delta_v, sum_costs
from hil.budgets.support import support_audit

__all__ = ["ARMS_DIR", "RL_ARM", "arm_records", "attribution", "route_cost", "mark_deciding", "charged_costs"]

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


def charged_costs(card: ExperimentCard, route: str, own: Costs, sources: tuple[str, ...], price) -> Costs:
    """What a route is charged: its own costs, its sources' collection and its upkeep."""
    return _charged(card, route, own, [{"name": s} for s in sources], price)[0]


def _charged(card: ExperimentCard, route: str, own: Costs, uses: list[dict], price) -> tuple[Costs, list[dict]]:
    """A route's own costs + its sources' collection costs + its recurring maintenance."""
    sources, parts = [], [own]
    for use in uses:
        costs, how = price(use["name"])
        parts.append(costs)
        sources.append({**use, "costs": asdict(costs), "how": how, "human_min": costs.human_min,
                        "cell_min": costs.reset_min + costs.cell_min})
    maint = card.arms.maintenance.of(route)
    return sum_costs(*parts, Costs(0.0, 0.0, 0.0, 0.0, 0.0, 0, maintenance_min=maint)), sources


def _row(card: ExperimentCard, name: str, route: str, base: dict, stats: dict | None, costs: Costs | None,
         rec: dict, price, supervised: dict) -> dict:
    r = ROUTES.get(route)
    uses = rec.get("sources", [{"name": s, "transitions": None} for s in (r.sources if r else ())])
    row = {"arm": name, "route": route, "defect_class": defect_class(route, [u["name"] for u in uses]),
           "status": rec.get("status", "ok"), "reason": rec.get("reason", ""), "details": rec.get("details", {}),
           "wall_s": rec.get("wall_s"), "env_steps": rec.get("env_steps", 0), "spare_core": rec.get("spare_core", []),
           "interventions_used": rec.get("interventions_used", 0),
           "cheaper": bool(r and r.cheaper), "rl_dependent": bool(r and r.rl_dependent) or any(
               u["name"] in RL_DEPENDENT_SOURCES for u in uses)}
    if row["status"] != "ok" or stats is None or costs is None:
        if row["status"] == "ok":
            row.update(status="failed", reason="no evaluation episodes found")
        return row
    charged, sources = _charged(card, route, costs, uses, price)
    extra = float(rec.get("extra_cycle_s", 0.0))
    watched = supervised.get(name)
    arm = {**stats, "mean_episode_s": stats["mean_episode_s"] + extra,
           "interventions_per_episode": (watched or supervised.get("baseline") or {}).get("takeovers_per_episode", 0.0)}
    ledger = delta_v(card, base, arm, charged)
    row.update(episodes=arm["episodes"], successes=arm["successes"], rate=arm["rate"], ci95=arm["ci95"],
               peak_force_events_per_episode=arm["peak_force_events_per_episode"],
               protective_stops_per_episode=arm["protective_stops_per_episode"], events_per_episode=arm_events(arm),
               interventions_per_episode=arm["interventions_per_episode"], supervised=watched,
               cycle_s=arm["mean_episode_s"], extra_cycle_s=extra, sources=sources,
               cost_terms={t["symbol"]: -t["value"] for t in ledger["terms"] if t["symbol"].startswith("C_")},
               own_costs=asdict(costs), costs=asdict(charged), cost=route_cost(ledger), delta_v=ledger["total"],
               failure_classes=arm.get("failure_classes", {}))
    return row


def attribution(card: ExperimentCard, run_dir: Path, scored: dict, base: dict | None, rl_costs: Costs | None,
                rl_record: dict | None = None, price=None, supervised: dict | None = None, score=None,
                rows_of=None) -> dict | None:
    """Rows for the RL candidate and every pre-registered arm; None without a baseline.
    `price(source) -> (Costs, how)` prices a data source; `supervised` maps an arm to its
    supervised evaluation (`hil.budgets.arms.watched.takeovers_per_episode`); `score(folder)`
    scores the competence evaluations under DIR/folder; `rows_of(sources)` loads the rows an
    offline arm learned from, for its support audit (the whole replay without it)."""
    if base is None:
        return None
    price = price or (lambda name: (Costs(0.0, 0.0, 0.0, 0.0, 0.0, 0), "not priced"))
    supervised = supervised or {}
    score = score or (lambda folder: {})
    records = arm_records(run_dir)
    rows = []
    if RL_ARM in scored or rl_record is not None:
        rl = {"status": "ok", "sources": [{"name": "demos", "transitions": None}], **(rl_record or {})}
        rows.append(_row(card, "online-rl", ONLINE, base, scored.get(RL_ARM), rl_costs, rl, price,
                         {**supervised, "online-rl": supervised.get(RL_ARM)}))
    th = card.thresholds
    for name, rec in records.items():
        if rec.get("route", name) not in card.arms.run:
            continue  # only what the card pre-registered is compared
        costs = costs_of(rec["costs"]) if isinstance(rec.get("costs"), dict) else None
        row = _row(card, name, rec.get("route", name), base, scored.get(name), costs, rec, price, supervised)
        if row["status"] == "ok":
            row["competence"] = competence(card, rec, row.get("rate"), run_dir, score)
        if row["route"].startswith("offline") and row["status"] == "ok":  # no credit outside its data's support
            learned = rows_of(tuple(u["name"] for u in rec.get("sources", []))) if rows_of else None
            audit = support_audit(run_dir, th.support_radius_mm, th.support_radius_rad, th.support_radius_n,
                                  th.support_max_outside, arm=name, replay=learned)
            row["support"] = {"pass": audit["pass"], "detail": audit["detail"]}
        rows.append(row)
    ran = {r["route"] for r in rows}
    missing = [a for a in card.arms.run if a not in ran]
    for a in missing:
        rows.append({"arm": a, "route": a, "defect_class": defect_class(a, ROUTES[a].sources), "status": "not run",
                     "reason": "pre-registered by the card but no record of it in this block", "details": {},
                     "cheaper": ROUTES[a].cheaper, "rl_dependent": ROUTES[a].rl_dependent})
    for r in rows:
        r["best"] = False
    w = card.delta_v.human
    engineering = [{"name": e.name, "changes": e.changes, "defect": e.defect, "engineer_min": e.engineer_min,
                    "maintenance_min": e.maintenance_min, "cost": w * (e.engineer_min + e.maintenance_min),
                    "weight": f"w_h {w:g} per engineer-minute, once + upkeep per quarter (in C_maint)"}
                   for e in card.arms.engineering]
    return {"rows": rows, "engineering": engineering, "deciding": None, "registered": list(card.arms.run),
            "pick": card.arms.pick,
            "non_inferiority_margin": card.arms.non_inferiority_margin,
            "cost_note": "cost = one-time C terms (the route's own, its data sources' collection, its upkeep per "
                         "quarter) + any recurring cycle-time cost (w_t·ΔT > 0), in ΔV units"}


def mark_deciding(table: dict | None, arm: str | None) -> None:
    """The ★: the row the verdict names, and only it."""
    if table is None:
        return
    table["deciding"] = arm
    for r in table["rows"]:
        r["best"] = r["arm"] == arm
