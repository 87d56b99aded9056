"""The block's summary.json: transition counts sent / received / de-duplicated against
the MCAP files, checkpoint versions, learner throughput, and evaluator success of the
final checkpoint beside the baseline on the block's slice."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

from hil.config import HilConfig
from hil.records import read_episode
from hil.resets.ledger import reset_ledger

__all__ = ["write_summary", "count_mcap_steps", "intervention_table", "intervention_routing", "select_checkpoint"]


def intervention_table(episodes: list[tuple[int, int, int, int, bool]], bins: int = 5) -> dict:
    """Intervention rate (operator steps / steps) and success against block progress.

    episodes: (actor steps so far, takeovers, operator steps, episode steps, success)."""
    total_steps = sum(e[3] for e in episodes)
    op_steps = sum(e[2] for e in episodes)
    rows = []
    if episodes:
        ordered = sorted(episodes)
        size = max(1, -(-len(ordered) // bins))
        for i in range(0, len(ordered), size):
            chunk = ordered[i:i + size]
            steps = sum(e[3] for e in chunk)
            rows.append({"steps_upto": chunk[-1][0], "episodes": len(chunk),
                         "takeovers_per_episode": sum(e[1] for e in chunk) / len(chunk),
                         "rate": sum(e[2] for e in chunk) / max(1, steps),
                         "success": sum(e[4] for e in chunk) / len(chunk)})
    return {"takeovers": sum(e[1] for e in episodes), "intervention_steps": op_steps,
            "rate": op_steps / max(1, total_steps), "by_steps": rows}


def intervention_routing(iv: dict) -> str:
    """Where the learner replayed a block's intervention steps from (`learner.interventions_to_demo`)."""
    return "the demo and online buffers" if iv.get("to_demo_buffer", True) else "the online buffer only"


def count_mcap_steps(folder: Path) -> tuple[int, int, int]:
    """(steps, episodes, closed episodes) over every MCAP file below folder."""
    steps = episodes = closed = 0
    for f in sorted(Path(folder).rglob("*.mcap")):
        s, summary = read_episode(f)
        steps += len(s)
        episodes += 1
        closed += summary is not None
    return steps, episodes, closed


VALIDATION_SEED0 = 70_000  # selection seeds: disjoint from the evaluation seeds (50 000 + i)


def select_checkpoint(cfg: HilConfig, policies: list[Path], echo=print) -> tuple[str, list[dict]]:
    """The candidate: the best of `block.select_checkpoints` streamed checkpoints (evenly spaced,
    the final one included) on `block.select_episodes` validation seeds; ties go to the later one.
    Late checkpoints can be worse than earlier ones, so the final one is not taken on trust."""
    from hil.actors.evaluate import evaluate

    k = cfg.block.select_checkpoints
    if k <= 1 or len(policies) == 1:
        return str(policies[-1]), []
    idx = sorted({round(i * (len(policies) - 1) / (k - 1)) for i in range(k)})
    rows = []
    for i in idx:
        r = evaluate(cfg, str(policies[i]), cfg.cell.slice, cfg.block.select_episodes, seed0=VALIDATION_SEED0)
        rows.append({"checkpoint": str(policies[i]), "validation_success": r.rate})
    best = max(range(len(rows)), key=lambda j: (rows[j]["validation_success"], j))
    echo("checkpoint selection on validation seeds: " + ", ".join(
        f"{Path(r['checkpoint']).stem.split('-')[1].lstrip('0')}→{r['validation_success']:.2f}" for r in rows)
         + f"; candidate {Path(rows[best]['checkpoint']).name}")
    return rows[best]["checkpoint"], rows


def write_summary(cfg: HilConfig, out: Path, wall_s: float, echo=print, baseline=None) -> dict:
    from hil.actors.evaluate import evaluate

    actors = {}
    episodes_table: list[tuple[int, int, int, int, bool]] = []
    reset_rows: list[dict] = []
    for status_file in sorted((out / "actors").glob("*/status.json")):
        st = json.loads(status_file.read_text())
        steps, eps, closed = count_mcap_steps(status_file.parent / "episodes")
        actors[status_file.parent.name] = {
            "sent_transitions": st["sent_transitions"], "sent_batches": st["sent_batches"],
            "resent_batches": st["resent_batches"], "mcap_steps": steps, "mcap_episodes": eps,
            "mcap_closed": closed, "episodes": st["episodes"], "successes": st["successes"],
            "swapped_versions": st["swapped_versions"], "stale_checkpoints": st["stale_checkpoints"],
            "rejected": st["rejected"], "drained": st["drained"], "projection_counts": st["projection_counts"],
            "estop_steps": st.get("estop_steps", 0), "operator": st.get("operator", {}),
            "operator_rejected": st.get("operator_rejected", {}), "human_charges_s": st.get("human_charges", {}),
            "reward_version": st.get("reward_version", ""), "reward_events": st.get("reward_events", {}),
            "classifier_steps": st.get("classifier_steps", 0), "quarantined_steps": st.get("quarantined_steps", 0),
            "faults_injected": st.get("faults_injected", {}), "reset_violations": st.get("reset_violations", 0),
            "classifier_disagreement": st.get("classifier_disagreement", 0),
        }
        reset_rows.extend(st.get("resets", []))
        for (steps_so_far, takeovers, op_steps, length), (_, success) in zip(st.get("interventions", []),
                                                                               st["episode_success"]):
            episodes_table.append((steps_so_far, takeovers, op_steps, length, success))
    learner = json.loads((out / "learner" / "status.json").read_text())
    policies = sorted((out / "learner" / "checkpoints").glob("policy-*.safetensors"))
    final = str(policies[-1]) if policies else ""
    mcap_total = sum(a["mcap_steps"] for a in actors.values())
    estop_total = sum(a["estop_steps"] for a in actors.values())  # E-stop steps never go to replay
    quarantined_total = sum(a["quarantined_steps"] for a in actors.values())  # nor do quarantined episodes
    received = learner["received"]
    online = received  # every accepted online transition, after de-duplication
    echo(f"evaluating the final checkpoint and the baseline on {cfg.cell.slice} "
         f"({cfg.block.eval_episodes} episodes each) ...")
    chosen, selection = select_checkpoint(cfg, policies, echo) if policies else ("", [])
    candidate = evaluate(cfg, chosen, cfg.cell.slice, cfg.block.eval_episodes,
                         out_dir=out / "eval" / "candidate") if chosen else None
    if baseline is None:
        baseline = evaluate(cfg, cfg.block.baseline, cfg.cell.slice, cfg.block.eval_episodes,
                            out_dir=out / "eval" / "baseline")
    summary = {
        "block": cfg.transport.block,
        "operator_mode": cfg.operator.mode,
        "wall_clock_s": wall_s,
        "cell_time_s": mcap_total / cfg.cell.control_hz,
        "transitions": {
            "sent": sum(a["sent_transitions"] for a in actors.values()),
            "received_deduplicated": online,
            "duplicates_dropped": learner["duplicates"],
            "mcap_steps": mcap_total,
            "estop_steps": estop_total,
            "quarantined_steps": quarantined_total,
            "match": online == mcap_total - estop_total - quarantined_total,
        },
        "interventions": {**intervention_table(episodes_table),
                          "to_demo_buffer": cfg.learner.interventions_to_demo,
                          "learner_intervened_steps": learner.get("intervened", 0)},
        "reset_ledger": reset_ledger(reset_rows, sum(a["episodes"] for a in actors.values())),
        "training_freezes": {"count": learner.get("freezes", 0), "frozen_s": learner.get("frozen_s", 0.0)},
        "reward": {
            "version": learner.get("reward_version", ""),
            "classifier": cfg.reward.classifier,
            "actor_versions": sorted({a["reward_version"] for a in actors.values()}),
            "classifier_disagreement_rate": (sum(a["classifier_disagreement"] for a in actors.values())
                                             / max(1, sum(a["classifier_steps"] for a in actors.values()))),
            "events": {k: sum(a["reward_events"].get(k, 0) for a in actors.values())
                       for k in ("ambiguity_band", "episode_conflict")},
            "refused_batches": learner["rejected"].get("reward_version", 0),
        },
        "human_time_s": {role: sum(a["human_charges_s"].get(role, 0.0) for a in actors.values())
                         for role in sorted({r for a in actors.values() for r in a["human_charges_s"]})},
        "learner": {"updates": learner["updates"], "final_version": learner["version"],
                    "utd_achieved": learner["updates"] / max(1, received - cfg.learner.warmup_transitions),
                    "rejected": learner["rejected"], "resumed_from": learner.get("resumed_from")},
        "checkpoints": {"final": final, "candidate": chosen, "selection": selection,
                        "versions": [int(p.stem.split("-")[1]) for p in policies]},
        "actors": actors,
        "evaluation": {"candidate": asdict(candidate) | {"rate": candidate.rate} if candidate else None,
                       "baseline": asdict(baseline) | {"rate": baseline.rate}},
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    c = summary["evaluation"]["candidate"]
    echo(f"transitions: sent {summary['transitions']['sent']}, received {online} after de-duplication, "
         f"MCAP steps {mcap_total} ({'match' if summary['transitions']['match'] else 'MISMATCH'})")
    led = summary["reset_ledger"]
    echo(f"resets: {led['resets']} ({led['reset_minutes']:.1f} cell-minutes, {led['manual_contacts']} manual, "
         f"{led['replaced_parts']} parts replaced, {led['quarantined_episodes']} episodes quarantined): "
         + ", ".join(f"{k} {v['count']}" for k, v in led["by_state"].items() if v["count"]))
    rw = summary["reward"]
    echo(f"reward version {rw['version']} ({'classifier ' + rw['classifier'] if rw['classifier'] else 'terms'})"
         + (f": classifier/evaluator disagreement {rw['classifier_disagreement_rate']:.3f}, "
            f"ambiguity events {rw['events']}" if rw["classifier"] else ""))
    iv = summary["interventions"]
    if iv["takeovers"]:
        echo(f"interventions: {iv['takeovers']} takeovers, {iv['intervention_steps']} operator steps "
             f"(rate {iv['rate']:.3f}), replayed from {intervention_routing(iv)}; by block progress:")
        for row in iv["by_steps"]:
            echo(f"  steps ≤ {row['steps_upto']:>6}: episodes {row['episodes']:>4}  takeovers/episode "
                 f"{row['takeovers_per_episode']:.2f}  intervention rate {row['rate']:.3f}  success {row['success']:.2f}")
    if c:
        echo(f"candidate {Path(chosen).name}: success {c['rate']:.2f} [{c['ci95'][0]:.2f}, {c['ci95'][1]:.2f}]"
             f"; baseline {baseline.rate:.2f} [{baseline.ci95[0]:.2f}, {baseline.ci95[1]:.2f}]")
    echo(f"summary: {out / 'summary.json'}")
    return summary
