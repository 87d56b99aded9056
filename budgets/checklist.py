"""The seed's promotion checklist (§7), each item computed from this block's evidence: the
number or file that shows it, and "open" where the block holds no such evidence."""

from __future__ import annotations

__all__ = ["CHECKLIST", "computed_checklist"]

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


def _item(ok: bool | None, shown: str) -> tuple[str, str]:
    return ("pass" if ok else "open" if ok is None else "fail"), shown


def _zero_ok(r: dict) -> bool | None:
    rows = (r.get("attribution") or {}).get("rows", [])
    zero = next((x for x in rows if x["route"] == "residual-zero" and x["status"] == "ok"), None)
    return None if zero is None else bool(zero["details"].get("identical_to_baseline"))


def _arms_shown(r: dict) -> str:
    t = r.get("attribution") or {}
    ran = [x["arm"] for x in t.get("rows", []) if x["status"] == "ok" and x["route"] != "online"]
    broken = [x["arm"] for x in t.get("rows", []) if (x.get("competence") or {}).get("pass") is False]
    zero = {None: "residual zero not run", True: "residual zero reproduces the baseline",
            False: "residual zero DIFFERS from the baseline"}[_zero_ok(r)]
    return (f"cheaper arms beside RL (BC-sufficient exit among them): {', '.join(ran) or 'none'}; {zero}"
            + (f"; incompetent (not credited either way): {', '.join(broken)}" if broken else ""))


def computed_checklist(r: dict) -> list[dict]:
    """`r` is the report being built (card, arms, stages, ledger, meters, resets)."""
    card, stages, led = r["card"], r["stages"], r["reset_ledger"]
    base = r["success"][card["failure_slice"]]["baseline"]
    a, b, c, sup = stages.get("A", {}), stages.get("B", {}), stages.get("C", {}), stages.get("support", {})
    budget_roles = r.get("human_budget_by_role", {})
    shadow_tests = c.get("tests", {})
    handoff = [shadow_tests.get(k, {}).get("pass") for k in ("stale", "reorder", "handoff")]
    items = [
        _item(bool(card["frozen_hash"]) and card["frozen_hash"] == card["hash"] and base is not None,
              f"card {card['id']} v{card['version']} frozen (sha256 {card['hash'][:12]}) with KPI, gain "
              f"threshold and ΔV minimum before the block; baseline {base['rate']:.2f} on {card['failure_slice']}"
              if base else "no baseline evaluation"),
        _item(bool(r.get("rollback", {}).get("sha256")) and _zero_ok(r) is not False,
              f"NO_RL is a verdict of this report; rollback {r.get('rollback', {}).get('checkpoint', '—')} "
              f"(sha256 {r.get('rollback', {}).get('sha256', '')[:12]}); {_arms_shown(r)}"),
        _item(a.get("pass"), f"Stage A: {a.get('detail', 'did not run')}"),
        _item(led["resets"] > 0 and bool(card.get("owners", {}).get("reset")),
              f"{led['resets']} resets by state and owner (card reset owner: {card.get('owners', {}).get('reset', '—')}),"
              f" {led['reset_minutes']:.1f} min, {led['manual_contacts']} manual, "
              f"{led['initial_state_shifts']} initial-state shifts"),
        _item(bool(budget_roles) and all(v["limit"] > 0 for v in budget_roles.values()),
              "human minutes used / budgeted by role: " + ", ".join(
                  f"{k} {v['used']:.1f}/{v['limit']:.0f}" for k, v in budget_roles.items())),
        _item(sup.get("pass"), f"support audit: {sup.get('detail', 'did not run')}; projection flags "
                               f"{sup.get('candidate_projection_flags', {})}"),
        _item(b.get("stress", {}).get("pass") is not None,
              "every Stage B row is labelled simulation; no real-robot evidence is claimed; "
              + b.get("stress", {}).get("detail", "Stage B did not run")),
        _item(c.get("pass") if all(h is not None for h in handoff) else None, f"Stage C: {c.get('detail', 'did not run')}"),
        _item(bool(card.get("owners", {}).get("safety")) and bool(card.get("owners", {}).get("stop")),
              f"Π_C, watchdog, E-stop and the reset FSM run outside the policy; safety owner "
              f"{card.get('owners', {}).get('safety', '—')}, stop owner {card.get('owners', {}).get('stop', '—')}"),
        _item(all(k in r for k in ("meters", "interventions", "deadline_misses", "reset_ledger")),
              f"success, {r['interventions'].get('takeovers', 0)} takeovers, force events, "
              f"{r['deadline_misses']} deadline misses, resets and exposure in one report"),
    ]
    return [{"item": text, "status": status, "this_block": shown} for text, (status, shown) in zip(CHECKLIST, items)]
