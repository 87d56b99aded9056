"""The promotion checklist, each item computed from this block's evidence with a condition
that can fail: the number or file that shows it, "fail" where the evidence contradicts it,
and "open" where the block holds no such evidence.

Item 2 names the rollback checkpoint's own hash (re-hashed now); item 7 fails on any figure
labelled real without a hardware record (DIR/hardware/); item 9 fails when a policy process
(learner, actor) was issued a safety credential, when the bus would take an E-stop clear from
anyone but a safety credential, or when the safety or stop owner is the learning owner;
item 10 fails when any of its measures is missing from the report.
"""

from __future__ import annotations

import json
from pathlib import Path

__all__ = ["CHECKLIST", "computed_checklist", "safety_evidence", "REPORTED_TOGETHER"]

# item 10's measures: name → (where in the report, is it there)
REPORTED_TOGETHER = {
    "success": lambda r: all((r["success"][r["card"]["failure_slice"]].get(a) or {}).get("rate") is not None
                             for a in ("baseline", "candidate")),
    "intervention": lambda r: "takeovers" in (r.get("interventions") or {}),
    "force/collision": lambda r: all("peak_force_events_per_episode" in (r["success"][r["card"]["failure_slice"]].get(a)
                                                                         or {}) for a in ("baseline", "candidate")),
    "latency": lambda r: bool(((r.get("deadlines") or {}).get("training") or {}).get("steps")),
    "reset": lambda r: (r.get("reset_ledger") or {}).get("resets", 0) > 0,
    "exposure": lambda r: any(m["meter"] == "force_impulse_ns" for m in r.get("meters", [])),
}
POLICY_PROCESSES = ("learner", "actor ")  # what runs or trains the learned policy


def safety_evidence(run_dir: Path, block: str) -> dict:
    """Who was issued which credential (DIR/keys/issued.json) and who the bus takes an E-stop clear from."""
    from hil.keys import Keys
    from hil.messages import OperatorMessage

    f = Path(run_dir) / "keys" / "issued.json"
    issued = json.loads(f.read_text()) if f.is_file() else {}
    clear = OperatorMessage("op", 1, 0.0, "safety_operator", "estop_clear").to_bytes()
    actors = sorted({p.split(":", 1)[1] for held in issued.values() for p in held if p.startswith("actor:")})
    senders = sorted({who for a in actors for who in Keys(block).senders(Keys(block).operator(a), clear)})
    return {"issued": issued, "estop_clear_senders": senders}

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


def _rollback(r: dict) -> tuple[bool | None, str]:
    rb = r.get("rollback") or {}
    ok = bool(rb.get("sha256")) and bool(rb.get("verified")) and _zero_ok(r) is not False
    return ok, (f"NO_RL is a verdict of this report; rollback checkpoint {rb.get('checkpoint') or '—'} "
                f"({rb.get('describes', '')}), sha256 {rb.get('sha256', '')[:16]} "
                + ("re-hashed now: unchanged" if rb.get("verified") else "**not verified**") + f"; {_arms_shown(r)}")


def _evidence_labels(r, path: str = "") -> list[tuple[str, str]]:
    """Every "evidence" label in the report, with where it sits."""
    out = []
    if isinstance(r, dict):
        for k, v in r.items():
            if k == "evidence" and isinstance(v, str):
                out.append((path or "report", v))
            else:
                out += _evidence_labels(v, f"{path}.{k}" if path else k)
    elif isinstance(r, list):
        for i, v in enumerate(r):
            out += _evidence_labels(v, f"{path}[{i}]")
    return out


def _separate(r: dict, run_dir: Path | None) -> tuple[bool | None, str]:
    labels = _evidence_labels(r)
    real = [where for where, label in labels if label != "simulation"]
    records = sorted((Path(run_dir) / "hardware").glob("*.json")) if run_dir else []
    if real and not records:
        return False, f"{len(real)} figure(s) labelled real with no hardware record (DIR/hardware/): {', '.join(real[:3])}"
    return True, (f"{len(labels) - len(real)} figures labelled simulation, {len(real)} real "
                  f"({len(records)} hardware records); no real-robot evidence is claimed without one")


def _outside_policy(r: dict) -> tuple[bool | None, str]:
    owners, ev = r["card"].get("owners", {}), r.get("safety_outside_policy") or {}
    problems = [f"the {role} owner is the learning owner ({owners.get('learning')})" for role in ("safety", "stop")
                if owners.get(role) and owners.get(role) == owners.get("learning")]
    held = {proc: [p for p in creds if p.startswith("safety:")] for proc, creds in ev.get("issued", {}).items()
            if proc.startswith(POLICY_PROCESSES)}
    problems += [f"the policy process {proc} holds {', '.join(keys)}" for proc, keys in held.items() if keys]
    problems += [f"the bus takes an E-stop clear from {who}" for who in ev.get("estop_clear_senders", [])
                 if not who.startswith("safety:")]
    if not ev.get("issued"):
        return None, "no record of the credentials issued (DIR/keys/issued.json)"
    if problems:
        return False, "; ".join(problems)
    return True, (f"Π_C, watchdog, E-stop and the reset FSM run outside the policy; safety owner "
                  f"{owners.get('safety', '—')}, stop owner {owners.get('stop', '—')}, learning owner "
                  f"{owners.get('learning', '—')}; no policy process holds a safety key; E-stop clears only from "
                  f"{', '.join(ev.get('estop_clear_senders', [])) or 'nobody'}")


def _together(r: dict) -> tuple[bool | None, str]:
    missing = [name for name, present in REPORTED_TOGETHER.items() if not present(r)]
    if missing:
        return False, "missing from this report: " + ", ".join(missing)
    dl = r["deadlines"]["training"]
    return True, (f"success, {r['interventions'].get('takeovers', 0)} takeovers, force events, latency (action age p99 "
                  f"{dl['age_p99_ms']:.2f} ms over {dl['steps']} training steps), {r['reset_ledger']['resets']} resets "
                  "and exposure in one report")


def computed_checklist(r: dict, run_dir: Path | None = None) -> list[dict]:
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
        _item(*_rollback(r)),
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
        _item(*_separate(r, run_dir)),
        _item(c.get("pass") if all(h is not None for h in handoff) else None, f"Stage C: {c.get('detail', 'did not run')}"),
        _item(*_outside_policy(r)),
        _item(*_together(r)),
    ]
    return [{"item": text, "status": status, "this_block": shown} for text, (status, shown) in zip(CHECKLIST, items)]
