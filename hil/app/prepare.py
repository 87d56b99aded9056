"""The stages before training, each a function `BlockState → BlockState`: freeze_card,
check_inputs, evaluate_baseline (the NO_RL exit), diagnose_chunks (an ACT baseline: NO_RL on
stale chunks or action semantics), check_feasibility (NO_RL when even a perfect candidate cannot
pay for the plan), admit_classifier (and the card's reward version), record_demos,
freeze_config. `hil.app.stages` re-exports them; `hil.app.block.STAGES` lists them in order.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import replace
from pathlib import Path

from hil import ENV_ID
from hil.app.block_state import BlockState, file_sha, watched, with_eval_worker
from hil.app.processes import BlockError
from hil.config import ConfigError, config_hash, to_toml
from hil.seeds import seed_range
from hil.viewlog import is_live

__all__ = ["freeze_card", "check_inputs", "evaluate_baseline", "diagnose_chunks", "check_feasibility",
           "admit_classifier", "record_demos", "freeze_config"]


def freeze_card(s: BlockState) -> BlockState:
    """Refuse a finished --out; freeze the card (copy + hash); the card rules slice, baseline, size."""
    from hil.budgets.arms.plan import start_refusals
    from hil.budgets.card import card_hash, load_card, signature_problems
    from hil.budgets.owners import registry_append

    from hil.proc import thread_problems

    too_many = thread_problems(s.cfg)
    if too_many:
        raise BlockError(too_many)
    try:
        card = load_card(s.card_path)
    except ConfigError as exc:
        raise BlockError(str(exc)) from exc
    refused = start_refusals(card.arms)
    if refused:
        raise BlockError(f"card {s.card_path}: " + "; ".join(refused))
    unsigned = signature_problems(card)
    if unsigned:
        raise BlockError(f"card {s.card_path} (v{card.version}, {card_hash(card)[:12]}) is not signed by every owner "
                         f"it names: {'; '.join(unsigned)}. Each owner signs this version before any block: "
                         f"`hil card sign {s.card_path} --owner ROLE`")
    cfg = s.cfg
    for field_name, mine, theirs in (("actor.env_id", cfg.actor.env_id, card.env_id),
                                     ("actor.success_from", cfg.actor.success_from, card.env_success),
                                     ("actor.success_return", cfg.actor.success_return, card.success_return),
                                     ("cell.slice", cfg.cell.slice, card.failure_slice),
                                     ("block.baseline", cfg.block.baseline, card.baseline),
                                     ("block.eval_episodes", cfg.block.eval_episodes, card.eval_episodes)):
        if mine == theirs or (field_name == "cell.slice" and card.env_id != ENV_ID):  # a stock env's slice is a label
            continue
        if field_name in s.overridden:  # the user asked for it on this command line: never replace it silently
            raise BlockError(f"--set {field_name}={mine!r} contradicts card {s.card_path}, which sets {theirs!r}: "
                             f"drop the --set, or run a card that says {mine!r} (--card)")
        if field_name.startswith("actor.success"):  # the card owns the success rule: nothing to say
            continue
        s.echo(f"card sets {field_name} = {theirs} (the config said {mine!r})")
    if card.env_id != ENV_ID and cfg.operator.mode == "scripted":
        raise BlockError(f"operator.mode = 'scripted' watches the insertion cell's geometry; {card.env_id} has none: "
                         "a person supervises a stock env (operator.mode = 'teleop', or 'stub' with a script)")
    # The person at the window is the safety operator when the card names them so: their window
    # gets the credential that clears an E-stop; every window learns who that person is.
    named_safety = bool(cfg.operator.person.strip()) and cfg.operator.person.strip() == card.owners.safety.strip()
    if named_safety and not cfg.operator.safety_credential:
        s.echo(f"operator.person {cfg.operator.person!r} is the card's safety owner: their window clears E-stops")
    cfg = replace(cfg, operator=replace(cfg.operator, safety_owner=card.owners.safety,
                                        safety_credential=cfg.operator.safety_credential or named_safety))
    cfg = replace(cfg, cell=replace(cfg.cell, slice=card.failure_slice),
                  actor=replace(cfg.actor, env_id=card.env_id, success_from=card.env_success,
                                success_return=card.success_return),
                  block=replace(cfg.block, baseline=card.baseline, eval_episodes=card.eval_episodes))
    from hil.budgets.approval import BASELINE_FILE, ApprovalError, approve_baseline

    try:
        cfg, approved = approve_baseline(card, cfg)
    except ApprovalError as exc:
        raise BlockError(str(exc)) from None
    if (s.out / "summary.json").exists() or (s.out / "report").exists():
        raise BlockError(f"{s.out} already holds a finished block; choose another --out (runs are never overwritten)")
    s.out.mkdir(parents=True, exist_ok=True)
    sha = file_sha(s.card_path)
    (s.out / "card.toml").write_bytes(s.card_path.read_bytes())
    (s.out / "card.sha256").write_text(card_hash(card) + "\n")
    registry_append({"event": "block", "card_id": card.id, "version": card.version, "sha256": card_hash(card),
                     "block_dir": str(s.out.resolve()), "signers": [(g.role, g.name, g.key[:16]) for g in card.signatures]})
    (s.out / BASELINE_FILE).write_text(json.dumps(approved, indent=1))
    if approved["kind"] == "act":
        s.echo(f"baseline: {approved['label']}, chunk {approved['chunk']}, horizon {approved['horizon']}; "
               f"the residual composes over it and its demos ({approved['demos']}) are the block's")
    from hil.budgets.trial import freeze_rollback

    freeze_rollback(s.out, card, cfg)  # what a trial would fall back to, hashed before any result
    return replace(s, cfg=cfg, card=card, card_file_sha=sha)


def evaluate_baseline(s: BlockState) -> BlockState:
    """The baseline on the failure slice; if it already meets the KPI: NO_RL, no training budget spent."""
    from hil.app.beside import evaluate_split
    from hil.budgets.card import card_hash

    card = s.card
    s.echo(f"card {card.id} v{card.version} ({card_hash(card)[:12]}): evaluating the baseline on "
           f"{card.failure_slice} ({card.eval_episodes} episodes) ...")
    t0 = time.monotonic()
    s = with_eval_worker(s)
    baseline = evaluate_split(s.eval_worker, s.cfg, card.baseline, card.failure_slice, card.eval_episodes,
                              seed_range("evaluation").start, s.out / "eval" / "baseline")
    s = replace(s, baseline_eval_s=time.monotonic() - t0)
    s.echo(f"baseline {baseline.rate:.2f} [{baseline.ci95[0]:.2f}, {baseline.ci95[1]:.2f}] "
           f"(KPI {card.thresholds.kpi_success:.2f})")
    s = replace(s, baseline=baseline)
    if baseline.rate < card.thresholds.kpi_success:
        watched(s, "baseline", card.baseline)
        return s
    s.echo("the baseline meets the card's KPI: NO_RL, no interaction budget spent on training")
    return _early_report(s, "no_rl: the baseline meets the KPI before training")


def diagnose_chunks(s: BlockState) -> BlockState:
    """An action-chunking baseline: shorter execution horizons and converted action semantics on the
    failure slice (hil.budgets.chunk_diagnosis); NO_RL before training when one of them meets the KPI."""
    from hil.budgets.approval import BASELINE_FILE
    from hil.budgets.chunk_diagnosis import diagnose_chunks as diagnose, no_rl_reason

    approved = json.loads((s.out / BASELINE_FILE).read_text())
    if approved.get("kind") != "act":
        return s
    why = no_rl_reason(diagnose(s.cfg, s.card, approved, s.out, s.echo))
    if why is None:
        s.echo("diagnosis: neither a shorter horizon nor converted actions meet the KPI; the block goes on")
        return s
    return _early_report(s, "no_rl: " + why.split(" — ")[0] + " (diagnosis before training)")


def _early_report(s: BlockState, why: str) -> BlockState:
    """The report of a block that ends before training: its config is frozen as it would have run."""
    from hil.budgets.card import card_hash
    from hil.budgets.report import build_report, write_report

    (s.out / "config.toml").write_text(to_toml(s.cfg))
    rep = build_report(s.out, s.card, None, why, 1.0 / s.cfg.cell.control_hz, card_hash(s.card))
    path = write_report(s.out, rep)
    from hil.budgets.owners import registry_append

    registry_append({"event": "verdict", "card_id": s.card.id, "version": s.card.version, "sha256": card_hash(s.card),
                     "block_dir": str(s.out.resolve()), "verdict": rep["verdict"]})
    s.echo(f"verdict {rep['verdict']}: " + "; ".join(rep["reasons"]) + f"\nreport: {path}")
    return replace(s, report=rep, report_path=path, finished=True)


def check_feasibility(s: BlockState) -> BlockState:
    """The best ΔV the card allows (perfect candidate, least costs of the plan): NO_RL if it cannot clear the minimum."""
    from hil.budgets.ledger import feasibility
    from hil.budgets.report import arm_stats

    cfg, card = s.cfg, s.card
    period = 1.0 / cfg.cell.control_hz
    base = arm_stats(sorted((s.out / "eval" / "baseline").glob("*.mcap")), card.thresholds.peak_force_n, period)
    f = feasibility(card, base, cfg.block.total_env_steps, cfg.operator.mode != "none", period,
                    cfg.resets.auto_reset_s)
    s.echo(f"feasibility: best ΔV {f['best_delta_v']:+.1f} {card.delta_v.unit} against the minimum "
           f"{f['min_delta_v']:+.1f} ({'feasible' if f['feasible'] else 'infeasible'})")
    if f["feasible"]:
        return s
    s.echo("even a perfect candidate cannot pay for this block under the card's weights: NO_RL before training")
    return _early_report(s, "no_rl: infeasible under the card's weights before training")


def check_inputs(s: BlockState) -> BlockState:
    """Refuse what would stop the block later before anything runs (the baseline's evaluation is
    minutes of cell time): no actor, a classifier the challenge set did not admit or that changed
    since."""
    cfg = s.cfg
    if cfg.block.actors < 0 or cfg.block.remote_actors < 0 or cfg.block.actors + cfg.block.remote_actors < 1:
        raise BlockError("a block needs at least one actor (block.actors local + block.remote_actors joined)")
    if cfg.reward.classifier:
        from hil.rewards.challenge import AdmissionError, admission

        try:
            verdict = admission(Path(cfg.reward.classifier))
        except AdmissionError as exc:
            raise BlockError(f"reward classifier refused: {exc}") from exc
        if cfg.reward.sparse:
            floor = cfg.reward.limits.sparse_min_tpr
            low = [f"{name} {r['tpr']:.2f}" for name, r in verdict["categories"].items()
                   if r.get("tpr") is not None and r["tpr"] < floor]
            if low:
                raise BlockError(f"reward.sparse: the classifier is the whole reward, and its challenge TPR is below "
                                 f"reward.limits.sparse_min_tpr = {floor:.2f} in {', '.join(low)}: a success it "
                                 "misses there earns nothing")
    if cfg.vision.enabled:
        from hil.vision import VisionError, load_encoder

        try:
            enc = load_encoder(cfg.vision.encoder, cfg.vision.encoder_sha256)
        except VisionError as exc:
            raise BlockError(str(exc)) from None
        # Every process of the block reads this file, and only with this hash.
        vision = replace(cfg.vision, encoder=str(Path(cfg.vision.encoder).resolve()), encoder_sha256=enc.sha256)
        s = replace(s, cfg=replace(cfg, vision=vision))
    return s


def admit_classifier(s: BlockState) -> BlockState:
    """The admitted classifier's cameras are rendered from here on; the reward version is checked."""
    cfg = check_inputs(s).cfg  # again: the file may have changed since the block began
    if not cfg.reward.classifier:
        return _check_reward_version(s)
    from hil.rewards.frames import CAMERAS

    cameras = tuple(dict.fromkeys((*cfg.cell.cameras.names, *CAMERAS)))
    s = replace(s, cfg=replace(cfg, cell=replace(cfg.cell, cameras=replace(cfg.cell.cameras, names=cameras))))
    return _check_reward_version(s)  # the classifier is part of the reward version


def _check_reward_version(s: BlockState) -> BlockState:
    from hil.rewards.runtime import reward_version

    mine = reward_version(s.cfg)
    if s.card.reward_version and s.card.reward_version != mine:
        raise BlockError(f"the card pre-registers reward version {s.card.reward_version}, this config gives {mine}: "
                         "a changed reward is a new experiment version")
    return s


def record_demos(s: BlockState) -> BlockState:
    """The block's own nominal-skill demos, unless the config names a folder of them."""
    cfg = s.cfg
    if cfg.block.demo_episodes <= 0 or cfg.block.demos:
        return s
    from hil.actors.evaluate import record_demos as record

    s.echo(f"recording {cfg.block.demo_episodes} successful nominal-skill demos on {cfg.cell.slice} ...")
    record(cfg, s.out / "demos", cfg.block.demo_episodes, only_success=True, seed=seed_range("demos").seed(0, cfg.block.seed),
           max_attempts=seed_range("demos").stride - 1)
    return replace(s, cfg=replace(cfg, block=replace(cfg.block, demos=str(s.out / "demos"))))


def freeze_config(s: BlockState) -> BlockState:
    """A block id, its signing keys (DIR/keys, owner-only), the keeper on, and the config every
    process reads: DIR/config.toml + its hash."""
    from hil.signing import block_principals, generate_block_keys
    from hil.zenoh_auth import write_users

    lc = s.cfg.learner
    if s.cfg.reward.sparse and s.cfg.operator.mode != "none" and not lc.interventions_to_demo:
        s.echo("note: reward.sparse with learner.interventions_to_demo = false: the person's corrections reach "
               "only the online buffer; HIL-SERL puts them in the demo buffer too, and with one bit of reward per "
               "episode they are most of what the learner is shown (NOTES.md: the vision card's sparse runs "
               "with them, 0.94 at 10 k env steps over three seeds)")
    block_id = f"b{int(time.time()) % 100000:05d}{os.getpid() % 1000:03d}"
    actors = [f"a{i}" for i in range(s.cfg.block.actors)] + [f"r{i}" for i in range(s.cfg.block.remote_actors)]
    principals = block_principals(actors, s.cfg.operator.mode != "none")
    keyring = generate_block_keys(s.out / "keys", principals)
    # Which process is handed which credential: the checklist reads it (the policy's processes
    # hold no safety key; only the safety operator's credential clears an E-stop).
    operator = "safety" if s.cfg.operator.safety_credential else "operator"
    issued = {"launcher": ["launcher"], "learner": ["learner"], "keeper": ["keeper"],
              **{f"actor {a}": [f"actor:{a}"] for a in actors},
              **({f"operator {a}": [f"{operator}:{a}"] for a in actors} if s.cfg.operator.mode != "none" else {})}
    (keyring / "issued.json").write_text(json.dumps(issued, indent=1))
    write_users(keyring, principals)  # zenoh's own authentication and ACL (hil.zenoh_auth)
    cfg = replace(s.cfg, transport=replace(s.cfg.transport, block=block_id, keyring=str(keyring.resolve())),
                  block=replace(s.cfg.block, keeper=True))
    if is_live(s.viz):
        from hil.viewlog import live_viewer

        cfg = replace(cfg, viz=replace(cfg.viz, live=live_viewer(s.viz, s.echo)))
    frozen = s.out / "config.toml"
    frozen.write_text(to_toml(cfg))
    (s.out / "config.sha256").write_text(config_hash(cfg) + "\n")
    return replace(s, cfg=cfg, frozen_config=frozen)
