"""The stages of a block, each a function `BlockState → BlockState` (the state: `hil.app.block_state`).

    prepare   `hil.app.prepare` (re-exported here): freeze_card, evaluate_baseline (the NO_RL
              exit), diagnose_chunks (an ACT baseline: NO_RL on stale chunks or action
              semantics), check_feasibility (NO_RL when even a perfect candidate cannot pay
              for the plan), admit_classifier (and the card's reward version), record_demos,
              freeze_config; `resume` picks a stopped block up where freeze_config left it
    train     the card's arms whose data exist already start in worker processes beside
              training (`hil.app.arms.start_independent_arms`); train: the processes,
              supervision, the halt
    evaluate  the RL-dependent arms start in worker processes (`hil.app.arms.start_arms`)
              while select_candidate (validation seeds), evaluate_candidate (evaluation
              seeds), regression (Stage B: stress and every other slice, `hil.app.regression`)
              and shadow (Stage C)
              run here; `hil.app.arms.finish_arms` collects them
    report    summarise, report (Stage A, the support audit, the ledger, the verdict;
              Stage D's trial card on PROMOTE), visualise

After every stage from the freeze on, `check_card_unchanged` refuses a card edited meanwhile.

A stage reads what earlier stages put in the state and adds its own typed result; a
stage that ends the block early sets `finished`. `hil.app.block.STAGES` lists them in order.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Callable

from hil.app.block_state import VALIDATION_SEED0, BlockState, file_sha, not_the_cell, watched, with_eval_worker
from hil.app.prepare import (admit_classifier, check_feasibility, check_inputs, diagnose_chunks, evaluate_baseline,
                             freeze_card, freeze_config, record_demos)
from hil.app.processes import BlockError, BlockProcesses
from hil.config import ConfigError, config_hash
from hil.proc import alive_from_earlier_run
from hil.seeds import seed_range
from hil.viewlog import is_live

__all__ = ["BlockState", "freeze_card", "check_inputs", "evaluate_baseline", "diagnose_chunks", "check_feasibility",
           "admit_classifier", "record_demos", "freeze_config", "train", "select_candidate", "evaluate_candidate",
           "shadow", "summarise", "check_card_unchanged", "report", "visualise", "VALIDATION_SEED0", "resume"]


def resume(out: Path, echo: Callable[[str], None] = print, viz: str | None = None) -> BlockState:
    """The state of a stopped block, as `freeze_config` left it, for `hil block run --resume DIR`:
    its frozen card and config (both hash-checked), its baseline from DIR/eval/baseline and its
    demos; nothing is recorded again. What a stopped block's evaluation stages had started is
    moved to DIR/superseded/<n>/ (records are never overwritten) and those stages run again."""
    import shutil

    from hil.actors.evaluate import success_row_of
    from hil.budgets.card import card_hash, load_card
    from hil.config import load_config

    out = Path(out)
    alive = alive_from_earlier_run(out)
    if alive:  # two runs of one block would write the same records
        raise BlockError(f"{out}: a process of this block's earlier run is still alive ({', '.join(alive)}); "
                         f"stop it (kill {' '.join(a.split('pid ')[1].rstrip(')') for a in alive)}) and resume again")
    if (out / "report").exists() or (out / "summary.json").exists():
        raise BlockError(f"{out} holds a finished block: nothing to resume")
    for name in ("card.toml", "card.sha256", "config.toml", "config.sha256"):
        if not (out / name).is_file():
            raise BlockError(f"{out} has no {name}: not a block that reached training (start a new block)")
    try:
        card, cfg = load_card(out / "card.toml"), load_config(out / "config.toml")
    except ConfigError as exc:
        raise BlockError(f"{out}: {exc}") from exc
    if card_hash(card) != (out / "card.sha256").read_text().strip():
        raise BlockError(f"{out}/card.toml no longer matches its frozen hash: the block cannot be resumed")
    if config_hash(cfg) != (out / "config.sha256").read_text().strip():
        raise BlockError(f"{out}/config.toml no longer matches its frozen hash: the block cannot be resumed")
    baseline = success_row_of(out / "eval" / "baseline", card.failure_slice, card.baseline)
    if baseline.episodes != card.eval_episodes:
        raise BlockError(f"{out}: the baseline evaluation holds {baseline.episodes} of the card's "
                         f"{card.eval_episodes} episodes: start a new block")
    later = [p for p in (*sorted((out / "eval").glob("*")), out / "eval-stages", out / "shadow", out / "arms")
             if p.exists() and p.name != "baseline"]
    if later:
        dest = out / "superseded" / str(len(list((out / "superseded").glob("*"))) + 1)
        for p in later:
            target = dest / p.relative_to(out)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.move(str(p), str(target))
        echo(f"set aside what the stopped block's evaluations had begun: {dest}")
    echo(f"resuming block {cfg.transport.block} in {out}: card {card.id} v{card.version}, baseline "
         f"{baseline.rate:.2f} (n={baseline.episodes}); actors and learner carry on from their records")
    return BlockState(cfg, out, out / "card.toml", echo, viz, card=card, card_file_sha=file_sha(out / "card.toml"),
                      baseline=baseline, frozen_config=out / "config.toml")


# -- train ----------------------------------------------------------------------------------------
def train(s: BlockState) -> BlockState:
    """Learner, keeper, operators and actors as processes until the quota or a halt."""
    from hil.app.progress import AFTER_TRAINING_PER_BASELINE_EVAL

    after = AFTER_TRAINING_PER_BASELINE_EVAL * s.baseline_eval_s  # 0 on a resumed block: not said
    with BlockProcesses(s.cfg, s.out, s.frozen_config, s.echo, after_training_s=after) as procs:
        procs.start()
        halt_reason = procs.watch()
        wall = procs.finish()
    return replace(s, halt_reason=halt_reason, wall_s=wall)


# -- evaluate -------------------------------------------------------------------------------------
def select_candidate(s: BlockState) -> BlockState:
    """The best of `block.select_checkpoints` streamed checkpoints (evenly spaced, the final one
    included) on `block.select_episodes` validation seeds; ties go to the later one. Late
    checkpoints can be worse than earlier ones, so the final one is not taken on trust."""
    from hil.app.beside import evaluate_split

    cfg = s.cfg
    s = with_eval_worker(s)
    s.echo(f"choosing the candidate among the streamed checkpoints, then evaluating it on {cfg.cell.slice} "
           f"({cfg.block.eval_episodes} episodes, the baseline's seeds) ...")
    policies = sorted((s.out / "learner" / "checkpoints").glob("policy-*.safetensors"))
    k = cfg.block.select_checkpoints
    if not policies:
        return s
    if k <= 1 or len(policies) == 1:
        return replace(s, candidate_file=str(policies[-1]))
    idx = sorted({round(i * (len(policies) - 1) / (k - 1)) for i in range(k)})
    rows = []
    for i in idx:
        r = evaluate_split(s.eval_worker, cfg, str(policies[i]), cfg.cell.slice, cfg.block.select_episodes,
                           VALIDATION_SEED0)
        rows.append({"checkpoint": str(policies[i]), "validation_success": r.rate})
    best = max(range(len(rows)), key=lambda j: (rows[j]["validation_success"], j))
    s.echo("checkpoint selection on validation seeds: " + ", ".join(
        f"{Path(r['checkpoint']).stem.split('-')[1].lstrip('0')}→{r['validation_success']:.2f}" for r in rows)
        + f"; candidate {Path(rows[best]['checkpoint']).name}")
    return replace(s, candidate_file=rows[best]["checkpoint"], selection=tuple(rows))


def evaluate_candidate(s: BlockState) -> BlockState:
    """The candidate on the baseline's evaluation seeds (DIR/eval/candidate, scored blinded later)."""
    from hil.app.beside import evaluate_split

    if not s.candidate_file:
        return s
    cfg = s.cfg
    s = with_eval_worker(s)
    s = replace(s, candidate=evaluate_split(s.eval_worker, cfg, s.candidate_file, cfg.cell.slice,
                                            cfg.block.eval_episodes, seed_range("evaluation").start,
                                            s.out / "eval" / "candidate"))
    watched(s, "candidate", s.candidate_file)
    return s

def shadow(s: BlockState) -> BlockState:
    """Stage C: the baseline acts, the candidate proposes; then the candidate's own fault tests over a
    signed bus (DIR/shadow/tests.json, their MCAP files in DIR/shadow/faults/)."""
    from hil.actors.shadow import run_shadow
    from hil.budgets.evidence import SHADOW_DIR

    if not s.candidate_file or not_the_cell(s, "Stage C (the shadow beside the nominal skill)"):
        return s
    n = s.card.thresholds.shadow_episodes
    s.echo(f"Stage C: shadow, {n} episodes on {s.card.failure_slice}, then the candidate under injected faults "
           "over the bus (late proposals, out-of-order checkpoints, a takeover, a rollback) ...")
    try:
        tests = run_shadow(s.cfg, s.card.baseline, s.candidate_file, s.card.failure_slice, n, s.out / SHADOW_DIR)
    except (OSError, ValueError, RuntimeError) as exc:  # a candidate that cannot load: no shadow evidence
        s.echo(f"Stage C could not run: {exc}")
        return s
    s.echo("fault tests: " + ", ".join(
        f"{k} {'pass' if t['pass'] else 'FAIL'} ({', '.join(f'{c} {v}' for c, v in t['counts'].items() if c != 'bus_refused')})"
        for k, t in tests.items()))
    return s


# -- report ---------------------------------------------------------------------------------------
def summarise(s: BlockState) -> BlockState:
    from hil.app.summary import echo_summary, write_summary

    summary = write_summary(s.cfg, s.out, s.wall_s, s.baseline, s.candidate, s.candidate_file, list(s.selection))
    echo_summary(summary, s.out, s.echo)
    return replace(s, summary=summary)


def check_card_unchanged(s: BlockState) -> BlockState:
    if file_sha(s.card_path) != s.card_file_sha:
        raise BlockError(f"the card {s.card_path} changed while the block ran: results kept in {s.out}, no report; "
                         f"an edited card is a new version and needs a new block")
    return s


def report(s: BlockState) -> BlockState:
    from hil.budgets.card import card_hash
    from hil.budgets.report import build_report, seal_evidence, write_report

    from hil.budgets.owners import registry_append

    seal_evidence(s.out)  # the hashes later reports check the records against
    rep = build_report(s.out, s.card, s.summary, s.halt_reason, 1.0 / s.cfg.cell.control_hz, card_hash(s.card))
    path = write_report(s.out, rep)
    registry_append({"event": "verdict", "card_id": s.card.id, "version": s.card.version, "sha256": card_hash(s.card),
                     "block_dir": str(s.out.resolve()), "verdict": rep["verdict"]})
    for row in (rep.get("attribution") or {}).get("rows", []):
        comp = row.get("competence") or {}
        s.echo(f"  {'★' if row.get('best') else ' '} {row['arm']:<16} " + (
            f"success {row['rate']:.2f} [{row['ci95'][0]:.2f}, {row['ci95'][1]:.2f}]  cost {row['cost']:8.1f}  "
            f"ΔV {row['delta_v']:+7.0f}" + (f"  incompetent: {comp['figure']}" if comp.get("pass") is False else "")
            + ("  (RL-dependent)" if row.get("rl_dependent") and row["route"] != "online" else "")
            if row["status"] == "ok" else f"{row['status']}: {row['reason']}"))
    s.echo(f"verdict {rep['verdict']}: " + "; ".join(rep["reasons"]))
    return replace(s, report=rep, report_path=path)


def visualise(s: BlockState) -> BlockState:
    if is_live(s.viz):
        s.echo(f"rerun: streamed live to {s.cfg.viz.live}" if s.cfg.viz.live else "rerun: no live view")
    elif s.viz:
        from hil.budgets.viz import write_rerun

        s.echo(f"rerun: {write_rerun(s.out, s.viz)}")
    s.echo(f"report: {s.report_path}")
    return s
