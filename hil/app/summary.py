"""The block's summary.json: transition counts sent / received / de-duplicated against the
MCAP files, checkpoint versions, learner throughput, interventions, resets, reward, and the
evaluator's success of the candidate beside the baseline. It reads the processes' status
files and the records; it runs nothing (the evaluation stages did)."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

from hil.budgets.interventions import intervention_routing, intervention_table
from hil.config import HilConfig
from hil.records import read_episode
from hil.resets.ledger import reset_ledger

__all__ = ["write_summary", "echo_summary"]

# status.json keys of an actor copied into the summary as they are (key in the summary ← in the status)
_ACTOR_KEYS = {"sent_transitions": "sent_transitions", "sent_batches": "sent_batches",
               "resent_batches": "resent_batches", "episodes": "episodes", "successes": "successes",
               "swapped_versions": "swapped_versions", "stale_checkpoints": "stale_checkpoints",
               "rejected": "rejected", "drained": "drained", "projection_counts": "projection_counts"}
_EMPTY = {"swapped_versions": [], "rejected": {}, "projection_counts": {}, "drained": False}  # a left actor's gaps
_ACTOR_OPTIONAL = {"estop_steps": ("estop_steps", 0), "hold_steps": ("hold_steps", 0), "operator": ("operator", {}),
                   "operator_rejected": ("operator_rejected", {}), "human_charges_s": ("human_charges", {}),
                   "reward_version": ("reward_version", ""), "reward_events": ("reward_events", {}),
                   "classifier_steps": ("classifier_steps", 0), "quarantined_steps": ("quarantined_steps", 0),
                   "faults_injected": ("faults_injected", {}), "reset_violations": ("reset_violations", 0),
                   "classifier_disagreement": ("classifier_disagreement", 0), "bus_refused": ("bus_refused", {}),
               "intervention_labels": ("intervention_labels", 0), "saturated_labels": ("saturated_labels", 0),
               "supervisor_view": ("supervisor_view", {}), "live_view": ("live_view", {}),
               "unsnapshotted_steps": ("unsnapshotted_steps", 0),  # recorded after a lost status snapshot
               "after_learner_end_steps": ("after_learner_end_steps", 0),
               "classifier_ended_early": ("classifier_ended_early", 0),
               "classifier_ended_on_failure": ("classifier_ended_on_failure", 0)}


def _actors(out: Path) -> tuple[dict, list, list]:
    """Per actor: its summary row; all episodes (for the intervention table); all reset rows."""
    actors, episodes, resets = {}, [], []
    for status_file in sorted((out / "actors").glob("*/status.json")):
        st = json.loads(status_file.read_text())
        if st.get("remote"):  # its records stay on its host: the counts it sent in its final status
            rec = st.get("records") or {"steps": st.get("sent_transitions", 0), "partial_steps": 0,
                                        "episodes": st.get("episodes", 0), "closed": st.get("episodes", 0)}
            steps, partial, eps, closed = rec["steps"], rec["partial_steps"], rec["episodes"], rec["closed"]
        else:
            steps, partial, eps, closed = _episode_counts(status_file.parent / "episodes")
        row = {k: st.get(src, _EMPTY.get(k, 0)) for k, src in _ACTOR_KEYS.items()}
        # An episode cut short by a killed actor was never sent (its transitions wait for the
        # episode's end): it is kept, readable, and counted apart.
        row.update(mcap_steps=steps, mcap_episodes=eps, mcap_closed=closed, mcap_partial_steps=partial,
                   incarnations=st.get("incarnations", 1), remote=bool(st.get("remote")),
                   left=bool(st.get("left")), records_verified=not st.get("remote") or "records" in st)
        row.update({k: st.get(src, default) for k, (src, default) in _ACTOR_OPTIONAL.items()})
        actors[status_file.parent.name] = row
        resets.extend(st.get("resets", []))
        for (so_far, takeovers, op_steps, length), (_, success) in zip(st.get("interventions", []),
                                                                         st.get("episode_success", [])):
            episodes.append((so_far, takeovers, op_steps, length, success))
    return actors, episodes, resets


def _views(cfg: HilConfig, actors: dict) -> dict:
    """What showing the cell to people cost: the supervisor's view (rendered only while an
    operator asked for it) and the live rerun stream, summed over the actors."""
    sv = [a["supervisor_view"] for a in actors.values() if a.get("supervisor_view")]
    lv = [a["live_view"] for a in actors.values() if a.get("live_view")]
    frames = sum(v.get("frames", 0) for v in sv)
    steps = sum(a["mcap_steps"] for a in actors.values()) or 1
    return {"supervisor_view_frames": frames,
            "supervisor_render_ms_per_frame": 1e3 * sum(v.get("render_s", 0.0) for v in sv) / frames if frames else 0.0,
            "supervisor_marks_ms_per_frame": 1e3 * sum(v.get("marks_s", 0.0) for v in sv) / frames if frames else 0.0,
            "live": cfg.viz.live, "live_streaming_at_end": any(v.get("on") for v in lv),
            "live_rendered_frames": sum(v.get("rendered", 0) for v in lv),
            "live_log_us_per_step": 1e6 * sum(v.get("log_s", 0.0) for v in lv) / steps if lv else 0.0}


def _episode_counts(folder: Path) -> tuple[int, int, int, int]:
    """(steps of closed episodes, steps of files cut short, episodes, closed episodes)."""
    steps = partial = closed = 0
    files = sorted(folder.glob("*.mcap"))
    for f in files:
        rows, record = read_episode(f)
        if record is None:
            partial += len(rows)
        else:
            steps, closed = steps + len(rows), closed + 1
    return steps, partial, len(files), closed


def _reward(cfg: HilConfig, learner: dict, actors: dict) -> dict:
    a = actors.values()
    return {"version": learner.get("reward_version", ""), "classifier": cfg.reward.classifier,
            "actor_versions": sorted({x["reward_version"] for x in a}),
            "classifier_disagreement_rate": (sum(x["classifier_disagreement"] for x in a)
                                             / max(1, sum(x["classifier_steps"] for x in a))),
            "events": {k: sum(x["reward_events"].get(k, 0) for x in a) for k in ("ambiguity_band", "episode_conflict")},
            "sparse": cfg.reward.sparse,
            "ended_by_classifier": sum(x["classifier_ended_early"] for x in a),  # before the cell's own end
            "ended_by_classifier_on_failure": sum(x["classifier_ended_on_failure"] for x in a),
            "refused_batches": learner["rejected"].get("reward_version", 0)}


def write_summary(cfg: HilConfig, out: Path, wall_s: float, baseline, candidate, chosen: str,
                  selection: list[dict]) -> dict:
    """DIR/summary.json from the status files and records; `baseline`/`candidate` are SuccessRows."""
    actors, episodes_table, reset_rows = _actors(out)
    rest_s = 60.0 * sum(json.loads(f.read_text()).get("rest_minutes", 0.0)
                        for f in sorted((out / "operators").glob("*/status.json")))  # the person's rests
    learner = json.loads((out / "learner" / "status.json").read_text())
    launcher = _launcher_status(out)
    policies = sorted((out / "learner" / "checkpoints").glob("policy-*.safetensors"))
    mcap_total = sum(a["mcap_steps"] for a in actors.values())
    estop_total = sum(a["estop_steps"] for a in actors.values())  # E-stop steps never go to replay
    hold_total = sum(a["hold_steps"] for a in actors.values())  # nor do an operator's silent holds
    quarantined_total = sum(a["quarantined_steps"] for a in actors.values())  # nor do quarantined episodes
    # nor, in a sparse block, the cell's steps after the classifier ended the learner's episode
    after_end_total = sum(a["after_learner_end_steps"] for a in actors.values())
    received = learner["received"]  # every accepted online transition, after de-duplication
    summary = {
        "block": cfg.transport.block, "operator_mode": cfg.operator.mode, "wall_clock_s": wall_s,
        "cell_time_s": mcap_total / cfg.cell.control_hz,
        "transitions": {"sent": sum(a["sent_transitions"] for a in actors.values()), "received_deduplicated": received,
                        "duplicates_dropped": learner["duplicates"], "mcap_steps": mcap_total,
                        "estop_steps": estop_total, "hold_steps": hold_total, "quarantined_steps": quarantined_total,
                        "after_learner_end_steps": after_end_total,
                        "match": received == mcap_total - estop_total - hold_total - quarantined_total - after_end_total},
        "interventions": {**intervention_table(episodes_table), "to_demo_buffer": cfg.learner.interventions_to_demo,
                          "learner_intervened_steps": learner.get("intervened", 0), **_labels(actors),
                          "supervisor": cfg.operator.supervisor.preset if cfg.operator.mode == "scripted" else "",
                          "fatigue_rest_s": rest_s},
        "reset_ledger": reset_ledger(reset_rows, sum(a["episodes"] for a in actors.values())),
        "training_freezes": {"count": learner.get("freezes", 0), "frozen_s": learner.get("frozen_s", 0.0)},
        "reward": _reward(cfg, learner, actors),
        "human_time_s": {role: sum(a["human_charges_s"].get(role, 0.0) for a in actors.values())
                         for role in sorted({r for a in actors.values() for r in a["human_charges_s"]})},
        "learner": {"updates": learner["updates"], "final_version": learner["version"],
                    "utd_achieved": learner["updates"] / max(1, received - cfg.learner.warmup_transitions),
                    "rejected": learner["rejected"], "resumed_from": learner.get("resumed_from"),
                    # updates/s over the last incarnation's time inside agent.update
                    "updates_per_s": (learner["updates"] - learner.get("resumed_updates", 0))
                    / max(learner.get("update_s", 0.0), 1e-9) if learner.get("update_s") else None,
                    "compiled": learner.get("compiled", False), "compile_fallback": learner.get("compile_fallback", ""),
                    "compile_speedup": learner.get("compile_speedup", 0.0), "compile_s": learner.get("compile_s", 0.0),
                    "compile_isa": learner.get("compile_isa", ""),
                    "gemm": learner.get("gemm", "torch"), "gemm_timings_ms": learner.get("gemm_timings_ms", {}),
                    "cpu_layout": launcher.get("cpu_layout", {}), "startup": _startup(launcher.get("startup", {})),
                    "process_cpu_s": launcher.get("cpu_s", {})},
        "checkpoints": {"final": str(policies[-1]) if policies else "", "candidate": chosen, "selection": selection,
                        "versions": [int(p.stem.split("-")[1]) for p in policies],
                        # a version an actor ran that the learner never wrote: a forged or foreign policy
                        "unknown_swapped": sorted({v for a in actors.values() for v in a["swapped_versions"]}
                                                  - {int(p.stem.split("-")[1]) for p in policies})},
        "actors": actors,
        "views": _views(cfg, actors),
        "bus_refused": _bus_refused(out, actors, learner),
        "restarts": _restarts(out),
        "evaluation": {"candidate": asdict(candidate) | {"rate": candidate.rate} if candidate else None,
                       "baseline": asdict(baseline) | {"rate": baseline.rate}},
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _labels(actors: dict) -> dict:
    """Intervention steps in residual mode, and those whose command the residual could not
    express (their replay label is clipped)."""
    n = sum(a.get("intervention_labels", 0) for a in actors.values())
    k = sum(a.get("saturated_labels", 0) for a in actors.values())
    return {"labels": n, "saturated_labels": k, "saturated_fraction": k / n if n else 0.0}


def _restarts(out: Path) -> dict:
    """The launcher's restarts of dead processes (DIR/restarts.jsonl, one line each)."""
    try:
        events = [json.loads(line) for line in (out / "restarts.jsonl").read_text().splitlines() if line.strip()]
    except OSError:
        events = []
    by: dict[str, int] = {}
    for e in events:
        by[e["process"]] = by.get(e["process"], 0) + 1
    return {"count": len(events), "by_process": by,
            "events": [{k: e[k] for k in ("t_s", "process", "exit_code", "restart")} for e in events]}


def _startup(marks: dict) -> dict:
    """When training began to run, s after the launcher started: the first actor's first env step,
    the learner's first update, and every process's marks (spawned, first heartbeat, first work)."""
    steps = [m["first_work_s"] for name, m in marks.items() if name != "learner" and "first_work_s" in m]  # actors
    return {"first_env_step_s": min(steps) if steps else None,
            "first_update_s": marks.get("learner", {}).get("first_work_s"), "processes": marks}


def _launcher_status(out: Path) -> dict:
    try:
        return json.loads((out / "launcher-status.json").read_text())
    except (OSError, ValueError):
        return {}


def _bus_refused(out: Path, actors: dict, learner: dict) -> dict:
    """Per process, what its signed transport refused (forged, unsigned, not authorized), and the total."""
    per = {a: row.get("bus_refused", {}) for a, row in actors.items()}
    per["learner"] = learner.get("bus_refused", {})
    for name, f in (("keeper", out / "keeper" / "status.json"), ("launcher", out / "launcher-status.json"),
                    *((f"op-{d.name}", d / "status.json") for d in sorted((out / "operators").glob("*")))):
        if f.is_file():
            per[name] = json.loads(f.read_text()).get("bus_refused", {})
    return {"by_process": per, "total": sum(sum(c.values()) for c in per.values())}


def echo_summary(summary: dict, out: Path, echo=print) -> None:
    t = summary["transitions"]
    echo(f"transitions: sent {t['sent']}, received {t['received_deduplicated']} after de-duplication, "
         f"MCAP steps {t['mcap_steps']} ({'match' if t['match'] else 'MISMATCH'})")
    led = summary["reset_ledger"]
    echo(f"resets: {led['resets']} ({led['reset_minutes']:.1f} cell-minutes, {led['manual_contacts']} manual, "
         f"{led['replaced_parts']} parts replaced, {led['quarantined_episodes']} episodes quarantined): "
         + ", ".join(f"{k} {v['count']}" for k, v in led["by_state"].items() if v["count"]))
    rw = summary["reward"]
    echo(f"reward version {rw['version']} ({'classifier ' + rw['classifier'] if rw['classifier'] else 'terms'})"
         + (f": classifier/evaluator disagreement {rw['classifier_disagreement_rate']:.3f}, "
            f"ambiguity events {rw['events']}" if rw["classifier"] else "")
         + (f"; sparse: the classifier ended {rw['ended_by_classifier']} learner episodes before the cell's end, "
            f"{rw['ended_by_classifier_on_failure']} of them episodes the evaluator judged failed"
            if rw.get("sparse") else ""))
    iv = summary["interventions"]
    if iv["takeovers"]:
        tr = iv["trend"]
        echo(f"interventions: {iv['takeovers']} takeovers, {iv['intervention_steps']} operator steps "
             f"(rate {iv['rate']:.3f}), replayed from {intervention_routing(iv)}; saturated labels "
             f"{iv['saturated_labels']}/{iv['labels']} ({iv['saturated_fraction']:.1%}); trend {tr['direction']}"
             + (f" (slope {tr['slope']:+.3f} [{tr['ci95'][0]:+.3f}, {tr['ci95'][1]:+.3f}] per block)"
                if tr.get("slope") is not None else "") + "; by block progress:")
        for row in iv["by_steps"]:
            echo(f"  steps ≤ {row['steps_upto']:>6}: episodes {row['episodes']:>4}  takeovers/episode "
                 f"{row['takeovers_per_episode']:.2f}  intervention rate {row['rate']:.3f}  success {row['success']:.2f}")
    c, b = summary["evaluation"]["candidate"], summary["evaluation"]["baseline"]
    if c:
        echo(f"candidate {Path(summary['checkpoints']['candidate']).name}: success {c['rate']:.2f} "
             f"[{c['ci95'][0]:.2f}, {c['ci95'][1]:.2f}]; baseline {b['rate']:.2f} [{b['ci95'][0]:.2f}, {b['ci95'][1]:.2f}]")
    rs = summary.get("restarts", {})
    if rs.get("count"):
        echo(f"restarts: {rs['count']} (" + ", ".join(f"{p} {n}" for p, n in rs["by_process"].items())
             + f"); partial episodes kept apart: {sum(a['mcap_partial_steps'] for a in summary['actors'].values())} "
               "steps never sent")
    unknown = summary["checkpoints"].get("unknown_swapped")
    if unknown:
        echo(f"WARNING: actors ran checkpoint versions the learner never wrote: {unknown}")
    refused = summary.get("bus_refused", {})
    if refused.get("total"):
        echo(f"bus: {refused['total']} messages refused (unsigned, forged or not authorized): " + ", ".join(
            f"{p} {sum(c.values())}" for p, c in refused["by_process"].items() if c))
    echo(f"summary: {out / 'summary.json'}")
