"""Handlers of the block, report, demo, BC, eval and process subcommands of `hil` (see hil/app/cli.py)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from hil.app.console import progress
from hil.viewlog import is_live

__all__ = ["add_commands"]


def _block_run(args) -> int:
    from hil.app.block import BlockError, run_block

    if args.config_option is not None:
        if args.config_file is not None and args.config_file != args.config_option:
            print(f"hil block run: two configs given ({args.config_file} and --config {args.config_option}); "
                  "name one", file=sys.stderr)
            return 2
        args.config_file = args.config_option
    if args.resume is not None and (args.config_file or args.overrides or args.card or args.out):
        print("hil block run: --resume DIR takes no CONFIG, --set, --card or --out: a stopped block goes on "
              "under its own frozen config and card", file=sys.stderr)
        return 2
    viz = args.viz or ""
    if viz and not (viz == "spawn" or viz.endswith(".rrd") or is_live(viz)):
        print(f"hil block run: --viz takes PATH.rrd, spawn, live or live=URL, got {viz!r}", file=sys.stderr)
        return 2
    out = args.resume or args.out or Path("runs") / time.strftime("block-%Y%m%d-%H%M%S")
    try:
        summary = run_block(args.config_file, out, args.overrides, card_path=args.card, viz=args.viz,
                            resume=args.resume is not None)
    except BlockError as exc:
        print(f"hil block run: {exc}", file=sys.stderr)
        return 130 if "interrupted" in str(exc) else 1
    return 0 if summary.get("transitions", {}).get("match", True) else 1


def _report(args) -> int:
    from hil.budgets.card import load_card
    from hil.budgets.report import build_report, write_report

    run = Path(args.run_dir)
    if args.viz and not (args.viz == "spawn" or args.viz.endswith(".rrd")):
        print(f"hil report: --viz takes PATH.rrd or spawn (live is for a running block), got {args.viz!r}",
              file=sys.stderr)
        return 2
    if not (run / "card.toml").is_file():
        print(f"hil report: {run} holds no frozen card (card.toml): not a block folder", file=sys.stderr)
        return 2
    card = load_card(run / "card.toml")
    summary = json.loads((run / "summary.json").read_text()) if (run / "summary.json").is_file() else None
    old = json.loads((run / "report" / "report.json").read_text()) if (run / "report" / "report.json").is_file() else {}
    report = build_report(run, card, summary, old.get("halt_reason", "regenerated"),
                          frozen_card_hash=(run / "card.sha256").read_text().strip())
    path = write_report(run, report)
    print(f"verdict {report['verdict']}: " + "; ".join(report["reasons"]))
    print(f"report: {path}")
    if args.viz:
        from hil.budgets.viz import write_rerun

        print(f"rerun: {write_rerun(run, args.viz)}")
    return 0


def _demos_record(args) -> int:
    from hil.actors.evaluate import record_demos
    from hil.config import load_config

    cfg = load_config(args.config, args.overrides)
    kept = record_demos(cfg, args.out, args.episodes, only_success=not args.keep_failures, seed=args.seed,
                        progress=progress("demos"), execution_noise=args.execution_noise)
    print(f"recorded {kept} demo episodes on slice {cfg.cell.slice} to {args.out}")
    return 0


def _bc_train(args) -> int:
    if args.policy == "act":
        return _act_train(args)
    from hil.learner.bc import BCConfig, train_bc

    manifest = train_bc(args.demos, args.out, BCConfig(epochs=args.epochs or 60, seed=args.seed),
                        progress=progress("epoch", lambda v: f"  validation MSE {v[0]:.4f}"))
    m = manifest["metrics"]
    print(f"BC policy {args.out}: {m['transitions']} transitions from {m['episodes']} episodes, "
          f"val MSE {m['val_mse']:.4f}, data {manifest['data_hash'][:12]}")
    return 0


def _act_train(args) -> int:
    from hil.config import load_config
    from hil.learner.act import ACTConfig, train_act
    from hil.rewards.classifier import file_sha256

    cfg = load_config(args.config, args.overrides)
    try:
        act = ACTConfig(chunk=args.chunk, horizon=args.horizon, ensemble=args.ensemble,
                        epochs=args.epochs or ACTConfig.epochs, seed=args.seed)
    except ValueError as exc:
        raise SystemExit(f"hil bc train --policy act: {exc}") from None
    manifest = train_act(args.demos, args.out, act, cfg.cell, init=args.init,
                         progress=progress("epoch", lambda v: f"  validation L1 {v[0]:.4f}"))
    m = manifest["metrics"]
    sha = file_sha256(Path(args.out))
    print(f"ACT policy {args.out}: chunk {act.chunk}, horizon {act.horizon}"
          f"{', temporal ensembling' if act.ensemble else ''}; {m['samples']} samples from {m['episodes']} episodes, "
          f"val L1 {m['val_l1']:.4f}, {m['train_seconds']:.0f} s; data {manifest['data_hash'][:12]}\n"
          f"sha256 {sha}  (a card approves it with baseline = \"{args.out}\", baseline_sha256 = \"{sha}\")")
    return 0


def _eval(args) -> int:
    from hil.actors.evaluate import evaluate
    from hil.config import load_config

    cfg = load_config(args.config, args.overrides)
    rows = []
    for name in [s.strip() for s in args.slices.split(",") if s.strip()]:
        r = evaluate(cfg, args.checkpoint, name, args.episodes, progress=progress(name))
        rows.append(r)
    print(f"{'slice':<16} {'success':>8} {'95% CI':>15} {'steps':>6}  policy: {args.checkpoint or 'nominal skill'}")
    for r in rows:
        print(f"{r.slice:<16} {r.rate:>8.3f} {f'[{r.ci95[0]:.3f}, {r.ci95[1]:.3f}]':>15} {r.mean_steps:>6.1f}  "
              + ", ".join(f"{k} {v}" for k, v in sorted(r.reasons.items())))
    if args.json:
        args.json.write_text(json.dumps([{**r.__dict__, "rate": r.rate} for r in rows], indent=2))
    return 0


def _add_block_command(sub) -> None:
    """`hil block run` and its options."""
    block = sub.add_parser("block", help="training blocks", description="Run a supervised training block.")
    bsub = block.add_subparsers(dest="block_command", required=True, metavar="ACTION")
    run = bsub.add_parser("run", help="a training block under an experiment card; report + verdict at the end",
                          description="Freeze the experiment card, evaluate the baseline (NO_RL at once if it "
                                      "meets the card's KPI), then start the learner, the budget keeper, N actors "
                                      "and their operators as separate processes on one zenoh session config "
                                      "(transport.*: peer mode on loopback by default, client mode against a zenoh router for actors on other "
                                      "hosts); show progress; stop cleanly on completion, a budget "
                                      "halt, Ctrl-C or SIGTERM; restart a process that dies (block.restarts); "
                                      "write DIR/summary.json and DIR/report/report.{md,json} with the verdict "
                                      "(PROMOTE / REVISE / NO_RL). --resume DIR continues a stopped block.")
    run.add_argument("config_file", type=Path, nargs="?", default=None, metavar="CONFIG",
                     help="block config TOML (default: built-in defaults)")
    run.add_argument("--config", dest="config_option", type=Path, default=None, metavar="CONFIG",
                     help="the same as the positional CONFIG, as every other command spells it")
    run.add_argument("--out", type=Path, default=None,
                     help="output folder, never overwritten (default: runs/block-<date>-<time>)")
    run.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                     help="override a config field, e.g. --set block.total_env_steps=2000")
    run.add_argument("--card", type=Path, default=None,
                     help="experiment card TOML (default: budgets/cards/default.toml); frozen and hashed at start")
    run.add_argument("--viz", default=None, metavar="PATH.rrd|spawn|live[=URL]",
                     help="rerun view of the block: PATH.rrd or spawn write it at the end from its records; live "
                          "streams it while it runs to a spawned viewer, live=rerun+http://HOST:PORT/proxy to a "
                          "running one (cameras, TCP, force, reward terms beside evaluator and classifier, "
                          "authority and phase, proposal/projected/sent; learner losses, UTD, checkpoints, "
                          "budget burn-down). An unreachable viewer is one warning line; the block goes on")
    run.add_argument("--resume", type=Path, default=None, metavar="DIR",
                     help="continue a stopped block (Ctrl-C, SIGTERM, a crash) to its planned end: same block id, "
                          "config, card, baseline and demos; actors and learner carry on from their records")
    run.set_defaults(handler=_block_run)


def add_commands(sub, add_config_args) -> None:
    _add_block_command(sub)
    rep = sub.add_parser("report", help="regenerate a block's report from its raw MCAP files (blinded)",
                         description="Recompute DIR/report/report.json and report.md from the MCAP files of a "
                                     "finished block: evaluation episodes are scored under shuffled arm codes, "
                                     "the meters come from the training episodes.")
    rep.add_argument("run_dir", type=Path, metavar="RUN_DIR")
    rep.add_argument("--viz", default=None, metavar="PATH.rrd|spawn", help="also write the run to rerun")
    rep.set_defaults(handler=_report)

    demos = sub.add_parser("demos", help="demonstrations", description="Record demonstrations.")
    dsub = demos.add_subparsers(dest="demos_command", required=True, metavar="ACTION")
    rec = dsub.add_parser("record", help="record nominal-skill episodes to MCAP (one file per episode)",
                          description="Run the nominal skill through the safety projection and write each "
                                      "episode to OUT/ep-*.mcap. Keeps successful episodes only, unless "
                                      "--keep-failures. The slice comes from the config (--set cell.slice=...).")
    add_config_args(rec)
    rec.add_argument("--episodes", type=int, default=20)
    rec.add_argument("--out", type=Path, required=True)
    rec.add_argument("--seed", type=int, default=0)
    rec.add_argument("--keep-failures", action="store_true")
    rec.add_argument("--execution-noise", type=float, default=0.0,
                     help="DART: the cell executes the skill's action plus Gaussian noise of this σ (normalized "
                          "units) while the record keeps the skill's own; 0 = plain demos")
    rec.set_defaults(handler=_demos_record)

    bc = sub.add_parser("bc", help="behaviour cloning", description="The approved imitation baseline.")
    bcsub = bc.add_subparsers(dest="bc_command", required=True, metavar="ACTION")
    train = bcsub.add_parser("train", help="train BC from demo MCAP files",
                             description="Fit a policy to demo actions; save weights as safetensors with a "
                                         "manifest (data hash, config, metrics; for --policy act also the chunk "
                                         "size, execution, observation layout and the action semantics of "
                                         "--config's cell, where the demos were recorded).")
    train.add_argument("--demos", type=Path, required=True)
    train.add_argument("--out", type=Path, required=True, help="policy file to write (.safetensors)")
    train.add_argument("--policy", choices=("mlp", "act"), default="mlp",
                       help="mlp: one action per step (MSE); act: an ACT-style chunk policy (L1 on K-action chunks)")
    train.add_argument("--epochs", type=int, default=0, help="0 = the policy's default (mlp 60, act 150)")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--chunk", type=int, default=5, help="act: actions per chunk (K)")
    train.add_argument("--horizon", type=int, default=1, help="act: steps executed per chunk before re-planning (1..K)")
    train.add_argument("--ensemble", action="store_true",
                       help="act: ACT's temporal ensembling (average the overlapping chunks) instead of the newest chunk")
    train.add_argument("--init", type=Path, default=None, help="act: fine-tune this chunk policy instead of a fresh one")
    add_config_args(train)
    train.set_defaults(handler=_bc_train)

    ev = sub.add_parser("eval", help="evaluate a checkpoint on named slices",
                        description="Run a policy file deterministically through Π_C on each slice and print "
                                    "the evaluator's success table with 95% Wilson intervals. Without a "
                                    "checkpoint, evaluates the nominal skill.")
    add_config_args(ev)
    ev.add_argument("checkpoint", nargs="?", default="", help="policy .safetensors (BC or RLPD)")
    ev.add_argument("--slices", default="tight-offset")
    ev.add_argument("--episodes", type=int, default=50)
    ev.add_argument("--json", type=Path, default=None)
    ev.set_defaults(handler=_eval)

    actor = sub.add_parser("actor", help="one actor process (started by `hil block run`)", add_help=False)
    actor.set_defaults(handler=lambda a: __import__("hil.actors.process", fromlist=["main"]).main(a.rest))
    actor.add_argument("rest", nargs=argparse.REMAINDER)
    learner = sub.add_parser("learner", help="the learner process (started by `hil block run`)", add_help=False)
    learner.set_defaults(handler=lambda a: __import__("hil.learner.process", fromlist=["main"]).main(a.rest))
    learner.add_argument("rest", nargs=argparse.REMAINDER)
    from hil.app.arm_commands import add_arm_commands
    from hil.app.card_commands import add_card_commands
    from hil.app.reward_commands import add_reward_commands

    add_reward_commands(sub, add_config_args)
    add_arm_commands(sub, add_config_args)
    add_card_commands(sub)
    from hil.app.vision_commands import add_vision_commands

    add_vision_commands(sub, add_config_args)
    from hil.app.export_commands import add_export_commands

    add_export_commands(sub)
    op = sub.add_parser("operator", help="attach a supervisor (scripted, teleop, stub) to an actor", add_help=False)
    op.set_defaults(handler=lambda a: __import__("hil.operator.process", fromlist=["main"]).main(a.rest))
    op.add_argument("rest", nargs=argparse.REMAINDER)
