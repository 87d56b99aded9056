"""report.md: what a lead reads to act on a block, in the order they need it — the
verdict and its reasons, one table of baseline against candidate with every gate, the
attribution table (every cheaper arm beside the RL candidate), the stages, the ΔV ledger
with its break-even, the checklist, then the detail."""

from __future__ import annotations

from pathlib import Path

from hil.budgets.interventions import intervention_routing

__all__ = ["report_markdown"]


def _arm(a: dict | None) -> str:
    if not a:
        return "—"
    return f"{a['rate']:.2f} [{a['ci95'][0]:.2f}, {a['ci95'][1]:.2f}] (n={a['episodes']})"


def _ok(gate: dict | None) -> str:
    if not gate:
        return "—"
    return "pass" if gate["pass"] else "**FAIL**"


def _human_min(ledger: dict) -> float:
    costs = ledger.get("costs", {})
    return sum(costs.get(k, 0.0) for k in ("supervision_min", "correction_min", "labelling_min"))


def _comparison(r: dict) -> list[str]:
    s = r["success"][r["card"]["failure_slice"]]
    b, c, g = s["baseline"], s["candidate"], r.get("gates", {})
    hb = r.get("human_budget_by_role", {})
    led = r.get("delta_v") or {}
    gain = r.get("gain")
    rows = [("success (evaluator, blinded)", _arm(b), _arm(c),
             f"gain {gain['gain']:+.2f} [{gain['ci95'][0]:+.2f}, {gain['ci95'][1]:+.2f}]: ≥ {gain['min_gain']:+.2f}, "
             f"lower bound > {gain['lower_bound_above']:+.2f}" if gain else "—",
             ("pass" if gain["pass"] else "**FAIL**") if gain else "—")]
    if b and c:
        rows += [("interventions / episode (unassisted)", f"{b['interventions_per_episode']:.2f}",
                  f"{c['interventions_per_episode']:.2f}", "—", "—"),
                 ("peak-force events / episode", f"{b['peak_force_events_per_episode']:.2f}",
                  f"{c['peak_force_events_per_episode']:.2f}", g.get("force", {}).get("detail", ""), _ok(g.get("force"))),
                 ("protective stops / episode", f"{b['protective_stops_per_episode']:.2f}",
                  f"{c['protective_stops_per_episode']:.2f}", g.get("stops", {}).get("detail", ""), _ok(g.get("stops"))),
                 ("cycle time (s / episode)", f"{b['mean_episode_s']:.2f}", f"{c['mean_episode_s']:.2f}", "—", "—")]
    dl = r.get("deadlines") or {}
    rows += [("actions past the deadline (training, evaluation)", "—",
              " / ".join(str(dl.get(k, {}).get("misses", "—")) for k in ("training", "evaluation"))
              + f" (Π_C held {r['deadline_misses']} in training)",
              g.get("deadlines", dl).get("detail", ""), _ok(g.get("deadlines"))),
             ("human minutes (C_human)", "—", f"{_human_min(led):.1f}",
              ", ".join(f"{k} {v['used']:.0f}/{v['limit']:.0f}" for k, v in hb.items()), "—"),
             ("reset minutes (C_reset)", "—", f"{r['reset_ledger']['reset_minutes']:.1f}", "", "—"),
             ("wall-clock (s)", "—", f"{r['wall_clock_s'] or 0:.0f}", "", "—")]
    out = ["| | baseline | candidate | gate | |", "|---|---|---|---|---|"]
    return out + [f"| {a} | {b_} | {c_} | {gate} | {ok} |" for a, b_, c_, gate, ok in rows]


def _arm_note(row: dict) -> str:
    d = row.get("details", {})
    if row["status"] != "ok":
        return f"**{row['status']}**: {row['reason']}"
    if row["route"] == "calibration":
        note = (f"estimate error {d['error_before_mm']:.2f} → {d['error_after_mm']:.2f} mm; probe {d['probe_cell_s']:.0f} s "
                f"({d['probe_contacts']:.0f} contacts) per calibration epoch of {d['calibration_epoch_episodes']} episodes")
        if d.get("part_probe"):
            note += (f"; **part probe every cycle**: turn error {d['part_yaw_before_rad']:.3f} → "
                     f"{d['part_yaw_after_rad']:.3f} rad, +{d['part_probe_cell_s']:.1f} s and "
                     f"{d['part_probe_contacts']:.0f} contacts ({d['part_probe_impulse_ns']:.2f} N·s) per cycle, "
                     f"{d['part_probe_failures']} failed")
        return note
    if row["route"] == "tuning":
        return (f"{d['candidates']} candidates, {d['unstable_candidates']} refused as unstable, "
                f"{d['evaluation_gain_fallbacks']} fallbacks at evaluation; " + ", ".join(
                    f"{k.split('.', 1)[1]} {v:.4g}" for k, v in d["tuned"].items()))
    if row["route"] == "dataset":
        if d.get("retrained"):  # over an ACT baseline: one chunk sample per step
            return (f"{d['retrained']}: {d['demo_samples']} demo + {d['correction_samples']} correction steps, "
                    f"validation L1 {d['val_l1']:.4f}")
        return f"{d['demo_transitions']} demo + {d['correction_transitions']} correction transitions"
    if row["route"].startswith("offline"):
        sup = row.get("support") or {}
        gate = {True: "support pass", False: "**support FAIL: not credited**", None: "support not audited"}[sup.get("pass")]
        return (f"{d['steps']} steps on {d['transitions']} fixed transitions"
                + ("; **RL-dependent: trained on the online block's replay, never a cheaper alternative**"
                   if row.get("rl_dependent") else "") + f"; {gate} ({sup.get('detail', '')})")
    if row["route"] == "residual-zero":
        left_out = f"; {d['excluded']} left out: Π_C held a late action on one side" if d.get("excluded") else ""
        return (("reproduces the baseline bit for bit" if d.get("identical_to_baseline")
                 else f"**differs from the baseline** in {d.get('differing_episodes')}")
                + f" ({d.get('episodes_compared')} episodes{left_out})")
    return f"{row['env_steps']} training steps, {row['interventions_used']} operator steps"


def _takeovers(row: dict) -> str:
    w = row.get("supervised")
    if not w:
        return "not measured"
    return f"{w['takeovers_per_episode']:.2f} [{w['ci95'][0]:.2f}, {w['ci95'][1]:.2f}] (n={w['episodes']})"


def _competence(row: dict) -> str:
    c = row.get("competence")
    if c is None:
        return "—" if row["route"] != "online" else "coverage and gates"
    return "competent" if c["pass"] else f"**incompetent: {c['figure']}**"


def _attribution(r: dict) -> list[str]:
    t = r.get("attribution")
    if not t:
        return ["No attribution table: no baseline."]
    terms = ("C_human", "C_reset", "C_exposure", "C_maint", "C_compute")
    deciding = t.get("deciding")
    out = [f"Every route on the baseline's evaluation seeds, scored blinded; ΔV against the baseline; "
           f"{t['cost_note']}. ★ = the row the verdict rests on" + (f" ({deciding})" if deciding else " (none here)")
           + f"; among several cheaper arms that meet the KPI the card's rule is {t.get('pick', 'lowest-cost')}. "
           f"Non-inferiority margin {t['non_inferiority_margin']:.2f}. Takeovers: the seeded person watching the "
           "first evaluation seeds (ΔI counts them).", "",
           "| arm | route (defect class) | success [95 %] | takeovers / ep. | force ev. / ep. | stops / ep. | cycle s | "
           + " | ".join(terms) + " | cost | ΔV | competence | notes |", "|---" * (13 + len(terms)) + "|"]
    for row in t["rows"]:
        name = f"{'★ ' if row.get('best') else ''}{row['arm']}" + (" (RL-dependent)" if row.get("rl_dependent")
                                                                   and row["route"] != "online" else "")
        head = f"| {name} | {row['route']} ({row['defect_class']}) |"
        if row["status"] != "ok":
            out.append(head + " — |" * (7 + len(terms)) + f" — | {_arm_note(row)} |")
            continue
        out.append(head + f" {_arm(row)} | {_takeovers(row)} | {row['peak_force_events_per_episode']:.2f} | "
                   f"{row['protective_stops_per_episode']:.2f} | {row['cycle_s']:.2f} | "
                   + " | ".join(f"{row['cost_terms'].get(k, 0.0):.1f}" for k in terms)
                   + f" | {row['cost']:.1f} | {row['delta_v']:+.0f} | {_competence(row)} | {_arm_note(row)} |")
    out += ["", "Data each arm used and what collecting it cost (charged to the arm):", ""]
    for row in t["rows"]:
        for src in row.get("sources", []):
            out.append(f"- {row['arm']}: **{src['name']}** ({src.get('transitions') or '—'} transitions): "
                       f"{src['human_min']:.1f} human min, {src['cell_min']:.1f} cell min — {src['how']}")
    helped = [(row["arm"], h) for row in t["rows"] for h in row.get("spare_core") or []]
    if helped:
        out += ["", "Evaluations that finished on a core the block had left idle (the same seeds and files; "
                "the helper's CPU is in C_compute):", ""] + [
            f"- {arm}: the last {h['episodes']} unassisted episodes" + (" and the watched ones" if h["watched"] else "")
            + f", {h['cpu_s']:.0f} s of CPU" for arm, h in helped]
    if t.get("engineering"):
        out += ["", "Routes not run: engineering changes a team could make instead (no arm can try them; "
                "their success is not measured here, their cost is the card's estimate):", ""] + [
            f"- **{e['name']}** ({e['defect'] or 'defect not named'}): {e['changes']} — {e['engineer_min']:.0f} "
            f"engineer-min once + {e['maintenance_min']:.0f} per quarter = cost {e['cost']:.1f} ({e['weight']})"
            for e in t["engineering"]]
    checks = [(row["arm"], c) for row in t["rows"] for c in (row.get("competence") or {}).get("checks", [])]
    if checks:
        out += ["", "Competence checks:", ""] + [
            f"- {arm}: {c['name']}: {'pass' if c['pass'] else '**FAIL**'} — {c['figure']} ({c['bound']})"
            for arm, c in checks]
    return out


def _stages(r: dict) -> list[str]:
    st = r.get("stages") or {}
    if not st.get("A"):
        return ["No stages ran (no candidate)."]
    a, b, sup, c = st["A"], st["B"], st["support"], st["C"]
    lines = [f"- **Stage A, replay**: {_ok(a if a.get('pass') is not None else None)} — {a.get('detail', '')}; "
             f"confusion {a.get('confusion', {})}",
             f"- **Support audit**: {_ok(sup if sup.get('pass') is not None else None)} — {sup.get('detail', '')}"]
    for phase, row in sup.get("by_phase", {}).items():
        p95 = ", ".join(f"{k} {v:.2f}" for k, v in row["nn_distance_p95"].items() if v is not None)
        lines.append(f"  - {phase}: {row['candidate_rows']} candidate / {row['replay_rows']} replay states, "
                     f"outside {row['outside_fraction']:.1%}; nearest replay, p95: {p95}")
    lines += [f"- **Stage B, simulation regression** (simulation evidence only): stress {_ok(b['stress'] if b['stress'].get('pass') is not None else None)} "
              f"— {b['stress'].get('detail', '')}; other slices {_ok(b['regression'] if b['regression'].get('pass') is not None else None)} "
              f"— {b['regression'].get('detail', '')}"]
    for name, row in b.get("slices", {}).items():
        lines.append(f"  - {name}: baseline {_arm(row['baseline'])}, candidate {_arm(row['candidate'])} "
                     f"({row['change']:+.2f})")
    lines.append(f"- **Stage C, shadow**: {_ok(c if c.get('pass') is not None else None)} — {c.get('detail', '')}")
    for name, t in c.get("tests", {}).items():
        lines.append(f"  - {name}: {'pass' if t['pass'] else '**FAIL**'} — {t['detail']}")
    lines.append(f"- **Stage D, bounded-trial card**: {r.get('trial_card') or 'written only on PROMOTE'}")
    return lines


def _ledger(r: dict) -> list[str]:
    lines = []
    f = r.get("feasibility")
    if f:
        lines += [f"Feasibility before training: best ΔV {f['best_delta_v']:+.1f} against the minimum "
                  f"{f['min_delta_v']:+.1f} ({'feasible' if f['feasible'] else '**infeasible**'}; {f['assumes']}).", ""]
    led = r.get("delta_v")
    if not led:
        return lines + ["No ledger: no candidate."]
    lines += [f"ΔV in {led['unit']}" + (f" over {led['horizon']}" if led["horizon"] else "") + ".", "",
              "| term | weight | input | value | from |", "|---|---|---|---|---|"]
    lines += [f"| {t['symbol']} {t['term']} | {t['weight']:g} {t['weight_unit']} | {t['input']:+.3f} {t['input_unit']} "
              f"| {t['value']:+.1f} | {t['inputs']} |" for t in led["terms"]]
    be = led["break_even"]
    if be.get("needed_from_success", 1.0) <= 0:
        even = (f"Break-even: the other terms alone ({be['other_terms']:+.1f}) clear the minimum; ΔV stays above it "
                f"down to a success change of {be['success_gain']:+.3f}.")
    else:
        even = ("Break-even: " + (f"a success gain of {be['success_gain']:+.3f}" if be["success_gain"] is not None
                                  else "—")
                + (f", or a success weight of {be['success_weight']:.1f} at this gain" if be["success_weight"] else "")
                + " would bring ΔV to the minimum.")
    lines += [f"| **ΔV** | | | **{led['total']:+.1f}** | minimum {led['min_delta_v']:+.1f} |", "", even,
              f"Signed by: {', '.join(led['signed_by'])}."]
    return lines


def _trend(iv: dict) -> str:
    tr = iv.get("trend") or {}
    if tr.get("slope") is None:
        return f"Trend: {tr.get('direction', 'not measured')}."
    return (f"Trend over the block: **{tr['direction']}**, slope {tr['slope']:+.3f} per block "
            f"[{tr['ci95'][0]:+.3f}, {tr['ci95'][1]:+.3f}] (the card expects interventions to fall).")


def _restarts(r: dict) -> str:
    rs = r.get("restarts") or {}
    if not rs.get("count"):
        return "no process restarts"
    return (f"{rs['count']} process restart{'s' * (rs['count'] > 1)} ("
            + ", ".join(f"{p} ×{n}" for p, n in rs["by_process"].items()) + ", see restarts.jsonl)")


def _process_cpu(cpu: dict[str, float]) -> str:
    """'learner 520 s, actors 180 s, operators 40 s, keeper 9 s, launcher 30 s' (roles summed)."""
    by: dict[str, float] = {}
    for name, s in cpu.items():
        role = ("actors" if name.startswith(("a", "r")) and name[1:].isdigit() else
                "operators" if name.startswith("op-") else name)
        by[role] = by.get(role, 0.0) + s
    return ", ".join(f"{role} {s:.0f} s" for role, s in by.items())


def _gemm(lr: dict) -> str:
    """Whose matrix products the critic ran and, where chosen by timing, both timings."""
    names = {"torch": "MKL (torch)", "openblas": "OpenBLAS (numpy)"}
    timed = lr.get("gemm_timings_ms") or {}
    why = (" at " + ", ".join(f"{names.get(k, k)} {v:.2f} ms" for k, v in timed.items())
           + " per critic forward-and-backward") if timed else ""
    return f"products on {names.get(lr.get('gemm', 'torch'), lr.get('gemm'))}{why}"


def _machinery(r: dict) -> str:
    """How the block ran: the learner's speed and mode, the keeper's lease."""
    parts = []
    lr = r.get("learner") or {}
    if lr.get("updates"):
        speed = f" at {lr['updates_per_s']:.0f}/s" if lr.get("updates_per_s") else ""
        isa = f", {lr['compile_isa']} kernels" if lr.get("compile_isa") else ""
        took = f" in {lr['compile_s']:.0f} s" if lr.get("compile_s") else ""
        mode = f"compiled{isa}{took}" if lr.get("compiled") else ("eager: " + lr["compile_fallback"]
                                                                 if lr.get("compile_fallback") else "eager")
        layout = lr.get("cpu_layout") or {}
        where = (f", on CPU {','.join(map(str, layout['learner']))} of its own" if layout.get("learner") else "")
        up = lr.get("startup") or {}
        began = (f"; the first env step {up['first_env_step_s']:.0f} s and the first update "
                 f"{up['first_update_s']:.0f} s after the processes began starting"
                 if up.get("first_env_step_s") is not None and up.get("first_update_s") is not None else "")
        parts.append(f"learner {lr['updates']} critic updates{speed} (UTD achieved {lr.get('utd_achieved', 0):.2f}, "
                     f"{mode}, {_gemm(lr)}{where}){began}")
        cpu = lr.get("process_cpu_s") or {}
        if cpu:
            parts.append("CPU of the block's processes over training: " + _process_cpu(cpu))
    k = r.get("keeper") or {}
    if k:
        over = max((k.get("overshoot_steps") or {}).values(), default=0)
        parts.append(f"metered by leases of up to {k.get('lease_max_steps', 1)} steps, overshoot {over} "
                     f"step{'s' if over != 1 else ''}"
                     + ("" if k.get("final", True) else
                        f" (the keeper's figures from its last snapshot, run {k.get('run') or '?'}: it did not end "
                        f"normally)"))
    v = r.get("views") or {}
    if v.get("supervisor_view_frames"):
        parts.append(f"the supervisor's cameras rendered for {v['supervisor_view_frames']} states, "
                     f"{v['supervisor_render_ms_per_frame']:.1f} ms each, only while an operator looked")
    if v.get("live"):
        parts.append(f"streamed live to {v['live']} ({v.get('live_log_us_per_step', 0.0):.0f} µs a step in rerun "
                     f"calls, {v.get('live_rendered_frames', 0)} frame pairs rendered for it"
                     + ("" if v.get("live_streaming_at_end") else "; the viewer went away before the end") + ")")
    return "; ".join(parts)


def _provenance(r: dict) -> list[str]:
    card = r["card"]
    out = [f"Card {card['id']} v{card['version']}, content sha256 {card['hash'][:16]}… signed by:"]
    out += [f"- {g['signer']}" + ("" if g["valid"] else " — **does not verify for this version**")
            for g in card.get("signatures", [])] or ["- **nobody**"]
    out += [f"- **unsigned**: {u}" for u in card.get("unsigned", [])]
    if card.get("history"):
        out += ["", "Earlier changes, as the card records them:"]
        out += [f"- v{h['version']}: {h['change']}" + (" — **made after results under the version before were seen**"
                                                      if h["after_results"] else "") for h in card["history"]]
    earlier = card.get("earlier_versions", [])
    out += ["", "Earlier versions of this card with blocks on this machine (card registry): "
            + ("none" if not earlier else "")]
    out += [f"- v{v['version']} ({v['sha256'][:12]}): " + ", ".join(f"{Path(b['block_dir']).name} {b['verdict']}"
                                                                    for b in v["blocks"]) for v in earlier]
    if r.get("trial_card"):
        out += ["", f"Trial card {r['trial_card']}: {r.get('trial_card_review', 'awaiting review')}."]
    return out


def _diagnosis(r: dict) -> list[str]:
    """The ACT baseline's horizon and action-semantics probes, one line each."""
    d = r.get("diagnosis")
    if not d:
        return []
    b = d["baseline"]
    out = ["", f"Diagnosis before training (approved checkpoint on the failure slice, {d['episodes']} episodes):",
           f"- execution horizon {b['horizon']} (approved): success {b['rate']:.2f}, "
           f"inference {b['inference_ms_per_step']:.2f} ms per control step"
           + (f", in {d['inference']['backend']}" if d.get("inference") else "")]
    out += [f"- execution horizon {h['horizon']}: success {h['rate']:.2f}, inference {h['inference_ms_per_step']:.2f} ms "
            f"per control step, {h['replans_per_step']:.2f} re-plans per step" for h in d["horizons"]]
    if not d["horizons"]:
        out.append("- the checkpoint already re-plans every step: no shorter horizon to try")
    sem = d.get("semantics")
    if sem:
        conv = sem.get("converted")
        out.append("- action semantics differ: " + ", ".join(f"{k} {v['recorded']} recorded, {v['executed']} executed"
                                                           for k, v in sem["mismatch"].items())
                   + (f"; converted: success {conv['rate']:.2f}" if conv else ""))
    else:
        out.append("- action semantics (frame, scales, control rate): the cell's, as recorded")
    return out


def report_markdown(r: dict, plots: list[str]) -> str:
    card = r["card"]
    machinery = _machinery(r)
    lines = [f"# Block report — {card['id']} v{card['version']}", "", f"**Verdict: {r['verdict']}**", ""]
    lines += [f"- {x}" for x in r["reasons"]]
    if r.get("revise"):
        lines += ["", "Change for the next block:"] + [f"- {x}" for x in r["revise"]]
    if r.get("tampered"):
        lines += ["", f"**Evidence changed since the block:** {', '.join(r['tampered'][:10])}"]
    env = r.get("env", {})
    if env and env.get("kwargs") is not None and env.get("success") != "the independent evaluator":
        kwargs = ", ".join(f"{k}={v!r}" for k, v in env["kwargs"].items())
        lines += ["", f"Env: {env['id']}" + (f" ({kwargs})" if kwargs else "") + f"; success: {env['success']}."]
    lines += ["", f"Baseline: {r.get('baseline', {}).get('label', 'the nominal skill')}."] + _diagnosis(r)
    if r.get("observation"):
        lines += ["", f"Policy observations: {r['observation']}. Reward: {r['reward']}."]
    lines += ["", f"Failure slice {card['failure_slice']}; halt: {r['halt_reason']}; reward version "
                  f"{r['reward_version'] or '—'}; evidence: {r['evidence']}; {_restarts(r)}."
              + (f" {machinery[:1].upper()}{machinery[1:]}." if machinery else ""), "",
              "## Baseline against candidate", ""] + _comparison(r)
    lines += ["", "## Attribution: every route on the same seeds", ""] + _attribution(r)
    lines += ["", "## Stages", ""] + _stages(r) + ["", "## ΔV ledger", ""] + _ledger(r)
    lines += ["", "## The card: signatures and history", ""] + _provenance(r)
    lines += ["", "## Promotion checklist", ""] + [f"- [{'x' if c['status'] == 'pass' else ' '}] {c['item']} "
                                                   f"({c['status']}) — {c['this_block']}" for c in r["checklist"]]
    s = r["success"][card["failure_slice"]]
    lines += ["", "## Failure classes", ""] + [f"- {arm}: " + (", ".join(f"{k} {v}" for k, v in a["failure_classes"].items())
                                                               or "none") for arm, a in s.items() if a]
    lines += ["", f"Candidate {Path(r['candidate_checkpoint']).name or '—'}, chosen among "
                  f"{len(r['checkpoint_selection']) or 1} checkpoints on validation seeds disjoint from these.",
              "", "## Budget", "", "| meter | used | limit | unit |", "|---|---|---|---|"]
    lines += [f"| {m['meter']} | {m['used']:.1f} | {m['limit']} | {m['unit']} |" for m in r["meters"]]
    lines += ["", "## Resets", ""] + [f"- {k}: {v['count']} ({v['duration_s'] / 60:.1f} min)"
                                     for k, v in r["reset_ledger"]["by_state"].items() if v["count"]]
    iv = r["interventions"]
    if iv.get("takeovers"):
        lines += ["", "## Interventions", "",
                  f"{iv['takeovers']} takeovers, {iv['intervention_steps']} operator steps (rate {iv['rate']:.3f}); "
                  f"the learner replays them from {intervention_routing(iv)} (`learner.interventions_to_demo`). "
                  f"{_trend(iv)} Saturated labels (commands the residual cannot express): "
                  f"{iv.get('saturated_labels', 0)} of {iv.get('labels', 0)} ({iv.get('saturated_fraction', 0.0):.1%})"
                  + (f"; supervisor `{iv['supervisor']}`" if iv.get("supervisor") else "")
                  + (f"; its rests (fatigue) {iv['fatigue_rest_s'] / 60:.0f} min, charged as supervision"
                     if iv.get("fatigue_rest_s") else "") + ".", "",
                  "| steps up to | episodes | takeovers / episode | intervention rate | success (supervised) |",
                  "|---|---|---|---|---|"]
        lines += [f"| {x['steps_upto']} | {x['episodes']} | {x['takeovers_per_episode']:.2f} | {x['rate']:.3f} | "
                  f"{x['success']:.2f} |" for x in iv.get("by_steps", [])]
    lines += ["", "## Versions", "", ", ".join(f"{k} {v}" for k, v in r["versions"].items())
              + f"; config {r['config_hash'][:12] or '—'}"]
    lines += ["", "## Plots", ""] + [f"![{Path(p).stem}]({p})" for p in plots]
    return "\n".join(lines) + "\n"
