"""The block-end report (ΔV and cost ledgers, verdict rules, promotion stages and
checklist): report.json + report.md.

Everything is recomputed from the raw records of the run: the evaluation episodes of
each arm (DIR/eval/<arm>/*.mcap, and Stage B's per slice) are scored *blinded* — under
shuffled codes, the arm names revealed only after the numbers are computed — the meters
come from the training episodes, Stage A and the support audit from the training
records and the learner's replay, Stage C from DIR/shadow/. `hil report DIR` and the
block end call the same function, so they agree by construction and from the same
bytes; a file changed since the block (by its SHA-256 in DIR/evidence.sha256.json)
makes the report say so and the verdict NO_RL.
"""

from __future__ import annotations

import hashlib
import json
import platform
import sys
from importlib import metadata
from pathlib import Path

import numpy as np

from hil import ENV_ID
from hil.budgets.arms.sources import load_sources, source_costs
from hil.budgets.arms.table import attribution, charged_costs, mark_deciding
from hil.budgets.arms.watched import SUPERVISED_DIR, takeovers_per_episode
from hil.budgets.card import (CARD_PURPOSE, METER_UNITS, ExperimentCard, card_hash, minutes_by_budget_role,
                               signature_problems)
from hil.budgets.owners import check_signature, describe, earlier_versions
from hil.budgets.checklist import computed_checklist, safety_evidence
from hil.budgets.deadlines import deadline_gate
from hil.budgets.stage_b import regression_stage
from hil.budgets.evidence import (MANIFEST, changed_evidence, evidence_manifest, replay_stage,
                                  shadow_stage)
from hil.budgets.ledger import block_costs, delta_v, feasibility
from hil.budgets.support import support_audit
from hil.budgets.timeline import episode_topics, forget_topics, training_timeline
from hil.budgets.trial import rollback_of, trial_review_status, write_trial_card
from hil.budgets.verdict import Evidence, decide_with_cause
from hil.config import config_hash, load_config
from hil.records import EPISODE_TOPIC, STEP_TOPIC
from hil.resets.ledger import reset_ledger
from hil.stats import gain_interval, wilson_interval

__all__ = ["arm_stats", "blinded_evaluation", "build_report", "write_report", "seal_evidence", "versions"]


def arm_stats(files: list[Path], peak_force_n: float, period_s: float) -> dict:
    """Evaluator success (Wilson 95 %), force and stop events per episode over MCAP episodes."""
    n = k = peaks = stops = 0
    steps = 0
    failures: dict[str, int] = {}
    for f in files:
        topics = episode_topics(f)
        ep = (topics.get(EPISODE_TOPIC) or [None])[-1]
        st = topics.get(STEP_TOPIC, [])
        if ep is None:
            continue  # an episode cut short is not evaluated
        n += 1
        k += bool(ep["success"])
        stops += ep["verdict_reason"] == "protective stop"
        if not ep["success"]:
            failures[ep["verdict_reason"]] = failures.get(ep["verdict_reason"], 0) + 1
        peaks += sum(s["force_n"] > peak_force_n for s in st)
        steps += len(st)
    lo, hi = wilson_interval(k, n)
    return {"episodes": n, "successes": k, "rate": k / n if n else 0.0, "ci95": [lo, hi],
            "peak_force_events_per_episode": peaks / max(1, n), "protective_stops_per_episode": stops / max(1, n),
            "mean_episode_s": steps * period_s / max(1, n), "interventions_per_episode": 0.0,
            "failure_classes": dict(sorted(failures.items(), key=lambda kv: -kv[1]))}


def blinded_evaluation(eval_dir: Path, peak_force_n: float, period_s: float, seed: int = 0) -> dict:
    """Score each arm under a shuffled code, then reveal which arm each code was."""
    arms = sorted(d.name for d in Path(eval_dir).iterdir() if d.is_dir()) if Path(eval_dir).is_dir() else []
    codes = [f"arm-{chr(65 + i)}" for i in range(len(arms))]
    order = np.random.default_rng(seed).permutation(len(arms))
    sealed = {codes[i]: arms[j] for i, j in enumerate(order)}  # opened only after scoring
    scored = {code: arm_stats(sorted((Path(eval_dir) / sealed[code]).glob("*.mcap")), peak_force_n, period_s)
              for code in codes}
    return {sealed[code]: {**stats, "blind_code": code} for code, stats in scored.items()}


def _learned_rows(run_dir: Path, cfg, sources: tuple[str, ...], card: ExperimentCard) -> dict | None:
    """The rows an arm learned from (its support audit's reference); None where they cannot be read."""
    try:
        return load_sources(run_dir, cfg, sources, card.arms.prior.path)[0]
    except (ValueError, OSError):
        return None


def _watched(run_dir: Path) -> dict[str, dict]:
    """Each arm's supervised evaluation (DIR/eval-supervised/<arm>/): takeovers per episode."""
    folder = Path(run_dir) / SUPERVISED_DIR
    out = {}
    for d in sorted(folder.iterdir()) if folder.is_dir() else []:
        stats = takeovers_per_episode(sorted(d.glob("*.mcap")), episode_topics) if d.is_dir() else None
        if stats is not None:
            out[d.name] = stats
    return out


def _training_meters(run_dir: Path, card: ExperimentCard, period_s: float) -> tuple[dict, list[dict], int]:
    rows = training_timeline(run_dir, card.thresholds.peak_force_n, period_s)
    meters = {"env_steps": sum(r["steps"] for r in rows), "episodes": len(rows),
              "contact_cycles": sum(r["contacts"] for r in rows),
              "force_impulse_ns": sum(r["impulse"] for r in rows),
              "peak_force_events": sum(r["peaks"] for r in rows)}
    return meters, [x for r in rows for x in r["reset_rows"]], len(rows)


def _keeper_status(run_dir: Path) -> dict | None:
    f = Path(run_dir) / "keeper" / "status.json"
    if not f.is_file():
        return None
    k = json.loads(f.read_text())
    # A snapshot (final false) is what a keeper killed mid-run, or an earlier run's, left: its
    # figures stand, and the report says whose they are.
    return {"halt": k.get("halt"), "overshoot_steps": k.get("overshoot_steps", 0),
            "wall_clock_s": k.get("wall_clock_s"), "deadline_misses": k.get("deadline_misses", 0),
            "lease_max_steps": k.get("lease_max_steps", 1), "run": k.get("run", ""), "final": bool(k.get("final"))}


def versions() -> dict[str, str]:
    """What produced the evidence: Python, the simulator, the learner, the transport, hil."""
    out = {"python": platform.python_version(), "platform": sys.platform}
    for dist in ("hil", "torch", "mujoco", "eclipse-zenoh", "gymnasium", "mcap", "numpy"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out


def _human(summary: dict, card: ExperimentCard, supervised: bool, train_steps: int, period_s: float) -> tuple:
    """Human seconds by charged role (supervision as the whole shift), and used/limit per budgeted role."""
    human = dict(summary.get("human_time_s", {}))
    if supervised:  # a person watches the whole shift, and rests on it (fatigue)
        human["supervision"] = train_steps * period_s + summary.get("interventions", {}).get("fatigue_rest_s", 0.0)
    used = minutes_by_budget_role(human)
    budget = {r: {"used": used[r], "limit": getattr(card.budget.human_by_role, r)} for r in used}
    return human, budget


def _arms_gate(card: ExperimentCard, table: dict | None) -> dict | None:
    """Every pre-registered arm ran and residual zero reproduced the baseline."""
    if not card.arms.run:
        return {"pass": True, "detail": "the card pre-registers no cheaper arm: RL is compared with the baseline only"}
    if table is None:
        return None
    rows = table["rows"]
    bad = [f"{r['arm']} {r['status']} ({r['reason']})" for r in rows if r["status"] != "ok"]
    zero = next((r for r in rows if r["route"] == "residual-zero" and r["status"] == "ok"), None)
    if zero is not None and not zero["details"].get("identical_to_baseline"):
        bad.append(f"residual zero differs from the baseline in {zero['details'].get('differing_episodes')}")
    detail = "; ".join(bad) if bad else (f"{len(rows) - 1} cheaper arm rows ran on the evaluation seeds"
                                          + ("; residual zero reproduces the baseline bit for bit" if zero else ""))
    return {"pass": not bad, "detail": detail}


def _gates(card: ExperimentCard, base: dict, cand: dict, stages: dict, table: dict | None = None) -> dict:
    th = card.thresholds
    d_force = cand["peak_force_events_per_episode"] - base["peak_force_events_per_episode"]
    d_stop = cand["protective_stops_per_episode"] - base["protective_stops_per_episode"]
    gates = {"force": {"pass": d_force <= th.max_force_event_increase,
                       "detail": f"peak-force events {d_force:+.2f}/episode (≤ {th.max_force_event_increase:+.2f})"},
             "stops": {"pass": d_stop <= th.max_protective_stop_increase,
                       "detail": f"protective stops {d_stop:+.2f}/episode (≤ {th.max_protective_stop_increase:+.2f})"}}
    for name, stage in (("deadlines", stages.get("deadlines", {})), ("stage_a", stages["A"]), ("stress", stages["B"]["stress"]),
                        ("regression", stages["B"]["regression"]), ("support", stages["support"]),
                        ("shadow", stages["C"])):
        if stage.get("pass") is not None:  # a stage that did not run gives no gate: the verdict says so
            gates[name] = {"pass": bool(stage["pass"]), "detail": stage["detail"]}
    arms = _arms_gate(card, table)
    if arms is not None:
        gates["arms"] = arms
    return gates


def _sparse_reward(cfg) -> tuple[bool, float | None]:
    """(reward.sparse, the classifier's threshold from its card, None when the card is gone)."""
    if cfg is None or not cfg.reward.sparse:
        return False, None
    from hil.rewards.runtime import reward_spec

    try:
        return True, float(reward_spec(cfg)["threshold"])
    except (OSError, ValueError, KeyError):
        return True, None


def _stages(run_dir: Path, card: ExperimentCard, period_s: float, weights, sparse=(False, None)) -> dict:
    th = card.thresholds
    if card.env_id != ENV_ID:  # a stock env: no slices, no skill to shadow, no cell features to audit
        na = {"pass": None, "detail": f"not applicable to {card.env_id}"}
        return {"A": replay_stage(run_dir, weights, th, *sparse), "B": {"stress": na, "regression": na, "slices": {}},
                "support": na, "C": na}
    score = lambda d: blinded_evaluation(d, th.peak_force_n, period_s)  # noqa: E731
    return {"A": replay_stage(run_dir, weights, th, *sparse),
            "B": regression_stage(run_dir, card.failure_slice, score, th.regression_margin, th.stress_margin),
            "support": support_audit(run_dir, th.support_radius_mm, th.support_radius_rad, th.support_radius_n,
                                     th.support_max_outside),
            "C": shadow_stage(run_dir, th.shadow_max_limit_increase)}


def card_provenance(card: ExperimentCard) -> dict:
    """Who signed this version and when, what changed in earlier versions (and whether after
    results), and the earlier versions of the same card that already had blocks here."""
    return {"signatures": [{"signer": describe(g), "valid": not check_signature(CARD_PURPOSE, card_hash(card), g, g.role,
                                                                                getattr(card.owners, g.role, ""))}
                           for g in card.signatures],
            "unsigned": signature_problems(card),
            "history": [{"version": h.version, "change": h.change, "after_results": h.after_results}
                        for h in card.history],
            "earlier_versions": earlier_versions(card.id, card_hash(card))}


from hil.budgets.approval import BASELINE_FILE  # noqa: E402
from hil.budgets.chunk_diagnosis import diagnosis_of  # noqa: E402


def _baseline_record(run_dir: Path, card: ExperimentCard) -> dict:
    """What the block approved as its baseline (OUT/baseline.json), or what the card names."""
    f = Path(run_dir) / BASELINE_FILE
    if f.is_file():
        return json.loads(f.read_text())
    return {"kind": "policy" if card.baseline else "skill",
            "label": f"policy file {card.baseline}" if card.baseline else "the nominal skill"}


def build_report(run_dir: Path, card: ExperimentCard, summary: dict | None, halt_reason: str,
                 period_s: float = 0.1, frozen_card_hash: str = "") -> dict:
    """The report's dict, from the run's records (parsed once, dropped when it is built)."""
    try:
        return _build_report(Path(run_dir), card, summary or {}, halt_reason, period_s, frozen_card_hash)
    finally:
        forget_topics()


def _trend_reasons(iv: dict) -> list[str]:
    """A reason to add when takeovers do not fall over the block, as the hypothesis expects."""
    trend = iv.get("trend") or {}
    if not (iv.get("takeovers") and trend.get("direction") in ("flat", "rising")):
        return []
    lo, hi = trend["ci95"]
    return [f"interventions do not fall over the block ({trend['direction']}: slope {trend['slope']:+.3f} "
            f"[{lo:+.3f}, {hi:+.3f}] per block): the supervisor's help did not taper as the hypothesis expects"]


def _gain(card: ExperimentCard, base: dict, cand: dict) -> dict:
    """The success gain, its 95 % interval and the card's two thresholds on it."""
    lo, hi = gain_interval(cand["successes"], cand["episodes"], base["successes"], base["episodes"])
    th = card.thresholds
    return {"gain": cand["rate"] - base["rate"], "ci95": [lo, hi], "min_gain": th.min_success_gain,
            "lower_bound_above": th.gain_lower_bound,
            "pass": cand["rate"] - base["rate"] >= th.min_success_gain and lo > th.gain_lower_bound}


def _build_report(run_dir: Path, card: ExperimentCard, summary: dict, halt_reason: str, period_s: float,
                  frozen_card_hash: str) -> dict:
    cfg = load_config(run_dir / "config.toml") if (run_dir / "config.toml").is_file() else None
    supervised = cfg is not None and cfg.operator.mode != "none"
    arms = blinded_evaluation(run_dir / "eval", card.thresholds.peak_force_n, period_s)
    watched = _watched(run_dir)
    for name, stats in arms.items():  # ΔI counts the person's takeovers where a supervised evaluation ran
        if name in watched:
            stats["interventions_per_episode"] = watched[name]["takeovers_per_episode"]
    base, cand = arms.get("baseline"), arms.get("candidate")
    train, reset_rows, n_eps = _training_meters(run_dir, card, period_s)
    resets = reset_ledger(reset_rows, n_eps)
    human, human_budget = _human(summary, card, supervised, train["env_steps"], period_s)
    iv = summary.get("interventions", {"takeovers": 0, "intervention_steps": 0})
    deadline_misses = sum(a.get("projection_counts", {}).get("rejected_stale", 0)
                          for a in summary.get("actors", {}).values())
    th = card.thresholds
    deadlines = deadline_gate(run_dir, th.action_deadline_s, th.max_deadline_misses, th.max_deadline_miss_rate)
    used = {**train, "takeovers": iv["takeovers"], "human_minutes": sum(human.values()) / 60.0,
            "reset_minutes": resets["reset_minutes"], "protective_stops": resets["by_state"]["protective_stop"]["count"]}
    meters = [{"meter": k, "used": used[k], "limit": getattr(card.budget, k), "unit": u,
               "exhausted": used[k] >= getattr(card.budget, k)} for k, u in METER_UNITS.items()]
    planned = cfg.block.total_env_steps if cfg is not None else 0
    feas = (feasibility(card, base, planned, supervised, period_s, cfg.resets.auto_reset_s)
            if base and cfg is not None else None)
    costs = block_costs(summary.get("human_time_s", {}), supervised, train["env_steps"], period_s,
                        resets["reset_minutes"], train["force_impulse_ns"], resets["replaced_parts"],
                        compute_min=float(summary.get("wall_clock_s") or 0.0) / 60.0,
                        rest_min=float(iv.get("fatigue_rest_s", 0.0)) / 60.0)
    timeline = training_timeline(run_dir, card.thresholds.peak_force_n, period_s)
    price = (lambda name: source_costs(name, run_dir, cfg, period_s, timeline, costs, card.arms.prior)) if cfg else None
    # The candidate is charged like every arm: the block, the demos it learned from, its upkeep.
    rl_costs = charged_costs(card, "online", costs, ("demos",), price) if price else costs
    ledger = delta_v(card, base, cand, rl_costs) if base and cand else None
    score = lambda folder: blinded_evaluation(run_dir / folder, card.thresholds.peak_force_n, period_s)  # noqa: E731
    table = attribution(card, run_dir, arms, base, costs if cand else None,
                        {"env_steps": train["env_steps"], "interventions_used": iv["intervention_steps"],
                         "wall_s": summary.get("wall_clock_s")} if cand else None, price, watched, score,
                        (lambda srcs: _learned_rows(run_dir, cfg, srcs, card)) if cfg else None)
    weights = (cfg or load_config()).cell.reward
    stages = _stages(run_dir, card, period_s, weights, _sparse_reward(cfg)) if cand else {"A": {}, "B": {"stress": {}, "regression": {}}, "support": {}, "C": {}}
    tampered = changed_evidence(run_dir) + tuple(
        f"summary.json: actors ran checkpoint version {v}, which the learner never wrote"
        for v in summary.get("checkpoints", {}).get("unknown_swapped", []))
    gates = _gates(card, base, cand, {**stages, "deadlines": deadlines}, table) if base and cand else {}
    diagnosis = diagnosis_of(run_dir)
    evidence = Evidence(base, cand, ledger, feas, deadline_misses, train["env_steps"], planned, tampered, gates, table,
                        diagnosis)
    verdict, reasons, changes, deciding = decide_with_cause(card, evidence)
    mark_deciding(table, deciding)
    reasons = [*reasons, *_trend_reasons(iv)]
    gain = _gain(card, base, cand) if base and cand else None
    report = {
        "card": {"id": card.id, "version": card.version, "hash": card_hash(card), "frozen_hash": frozen_card_hash,
                 "hypothesis": card.hypothesis, "failure_slice": card.failure_slice,
                 "owners": {k: getattr(card.owners, k) for k in ("task", "safety", "learning", "reset", "stop")},
                 **card_provenance(card)},
        "env": _env_record(card, cfg), "baseline": _baseline_record(run_dir, card), "diagnosis": diagnosis,
        "verdict": verdict, "reasons": reasons, "revise": changes,
        "reward_version": summary.get("reward", {}).get("version", ""), "halt_reason": halt_reason,
        **_inputs_record(cfg, summary.get("reward", {})),
        "success": {card.failure_slice: {"baseline": base, "candidate": cand}},
        "candidate_checkpoint": summary.get("checkpoints", {}).get("candidate", ""),
        "checkpoint_selection": summary.get("checkpoints", {}).get("selection", []),
        "meters": meters, "human_minutes_by_role": {k: v / 60.0 for k, v in human.items()},
        "human_budget_by_role": human_budget, "interventions": iv, "reset_ledger": resets,
        "gain": gain, "feasibility": feas, "delta_v": ledger, "attribution": table, "supervised_evaluation": watched, "deadline_misses": deadline_misses,
        "deadlines": deadlines, "stages": stages,
        "gates": evidence.gates, "tampered": list(tampered), "wall_clock_s": summary.get("wall_clock_s"),
        "restarts": summary.get("restarts", {"count": 0, "by_process": {}, "events": []}),
        "keeper": _keeper_status(run_dir), "learner": summary.get("learner", {}), "views": summary.get("views", {}), "cell_time_s": train["env_steps"] * period_s,
        "versions": versions(), "config_hash": config_hash(cfg) if cfg is not None else "",
        "rollback": rollback_of(run_dir),
        "evidence": "simulation",
    }
    report["safety_outside_policy"] = safety_evidence(run_dir, cfg.transport.block if cfg is not None else "")
    report["checklist"] = computed_checklist(report, run_dir)
    return report


def _inputs_record(cfg, reward_summary: dict | None = None) -> dict:
    """What the policy saw and what its reward was, in words (a stock env: its own); a sparse
    block's line adds, from the summary's reward record, how often the classifier ended the
    learner's episode before the cell did."""
    if cfg is None or cfg.actor.env_id != ENV_ID:
        return {"observation": "", "reward": ""}
    from hil.rewards.runtime import reward_description
    from hil.vision import observation_description

    reward, rw = reward_description(cfg), reward_summary or {}
    if cfg.reward.sparse and "ended_by_classifier" in rw:
        reward += (f"; in this block the classifier ended {rw['ended_by_classifier']} learner episodes before "
                   f"the cell did, {rw['ended_by_classifier_on_failure']} of them episodes the evaluator "
                   f"judged failed")
    return {"observation": observation_description(cfg), "reward": reward}


def _env_record(card, cfg) -> dict:
    """The env under test: the cell, or a stock env with its gym.make kwargs and success rule."""
    if card.env_id == ENV_ID:
        return {"id": ENV_ID, "kwargs": {}, "success": "the independent evaluator"}
    rule = (f"episode return ≥ {card.success_return:g}" if card.env_success == "return"
            else f"info[{card.env_success!r}]")
    return {"id": card.env_id, "kwargs": dict(cfg.actor.env_kwargs) if cfg is not None else {}, "success": rule}


def seal_evidence(run_dir: Path) -> Path:
    """At the block's end: the SHA-256 of every record the verdict rests on (once; never rewritten)."""
    path = Path(run_dir) / MANIFEST
    if not path.exists():
        path.write_text(json.dumps(evidence_manifest(run_dir), indent=1))
    return path


def write_report(run_dir: Path, report: dict) -> Path:
    """report.json, report.md and the plots; on PROMOTE, the unsigned bounded-trial card."""
    from hil.budgets.card import load_card
    from hil.budgets.plots import write_plots
    from hil.budgets.report_md import report_markdown

    out = Path(run_dir) / "report"
    out.mkdir(parents=True, exist_ok=True)
    card = load_card(Path(run_dir) / "card.toml")
    if report["verdict"] == "PROMOTE":
        cfg = load_config(Path(run_dir) / "config.toml")
        manifest = Path(run_dir) / MANIFEST
        sha = hashlib.sha256(manifest.read_bytes()).hexdigest() if manifest.is_file() else ""
        report["trial_card"] = str(write_trial_card(run_dir, card, (cfg.cell.safety.workspace_lo,
                                                                    cfg.cell.safety.workspace_hi),
                                                    report["candidate_checkpoint"], report["rollback"], sha))
        report["trial_card_review"] = trial_review_status(Path(report["trial_card"]))
    (out / "report.json").write_text(json.dumps(report, indent=2))
    pngs = write_plots(run_dir, card, report)
    (out / "report.md").write_text(report_markdown(report, [p.name for p in pngs]))
    return out / "report.md"
