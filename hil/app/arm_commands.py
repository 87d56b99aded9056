"""`hil arm run ROUTE --run DIR`: one cheaper arm on a block's data, on its own.

It reads DIR's frozen config and card, its demos, replay and baseline evaluation, runs
the route (`hil.app.arms`), and prints the arm's row against DIR's baseline. A block
whose evidence is sealed (its report ran) is never written into: give `--out`, and the
arm's records go there (OUT/arms/<arm>/, OUT/eval/<arm>/).
"""

from __future__ import annotations

import sys
from pathlib import Path

__all__ = ["add_arm_commands"]


def _arm_run(args) -> int:
    from hil.app.arms import arm_context
    from hil.budgets.arms.runners import run_arm
    from hil.budgets.arms.table import route_cost
    from hil.budgets.card import load_card
    from hil.budgets.evidence import MANIFEST
    from hil.budgets.ledger import costs_of, delta_v
    from hil.budgets.report import arm_stats
    from hil.config import load_config

    run = Path(args.run)
    if not (run / "config.toml").is_file() or not (run / "card.toml").is_file():
        print(f"hil arm run: {run} holds no frozen config.toml and card.toml: not a block folder", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else run
    if out == run and (run / MANIFEST).is_file():
        print(f"hil arm run: {run}'s evidence is sealed (its report ran); give --out NEWDIR for the arm's records",
              file=sys.stderr)
        return 2
    cfg = load_config(run / "config.toml", args.overrides)
    card = load_card(args.card or run / "card.toml")
    ctx = arm_context(run, out, cfg, card, print, args.seed)
    period = 1.0 / cfg.cell.control_hz
    base_files = sorted((run / "eval" / "baseline").glob("*.mcap"))
    base = arm_stats(base_files, card.thresholds.peak_force_n, period) if base_files else None
    status = 0
    for rec in run_arm(ctx, args.route):
        if rec["status"] != "ok":
            status = 1
            continue
        stats = arm_stats(sorted((out / rec["eval"]).glob("*.mcap")), card.thresholds.peak_force_n, period)
        line = f"{rec['name']}: success {stats['rate']:.2f} [{stats['ci95'][0]:.2f}, {stats['ci95'][1]:.2f}] (n={stats['episodes']})"
        if base is not None:
            stats = {**stats, "mean_episode_s": stats["mean_episode_s"] + rec.get("extra_cycle_s", 0.0)}
            ledger = delta_v(card, base, stats, costs_of(rec["costs"]))
            line += (f"; baseline {base['rate']:.2f}; own cost {route_cost(ledger):.1f}, ΔV {ledger['total']:+.0f} "
                     f"{card.delta_v.unit} (`hil report` adds its data's collection and its upkeep)")
        print(line)
    print(f"records: {out / 'arms'}")
    return status


def add_arm_commands(sub, add_config_args) -> None:
    from hil.budgets.arms.routes import ROUTE_NAMES, ROUTES

    arm = sub.add_parser("arm", help="the cheaper arms: calibration, tuning, dataset correction, offline",
                         description="Run the cheaper routes the verdict compares with RL.")
    asub = arm.add_subparsers(dest="arm_command", required=True, metavar="ACTION")
    run = asub.add_parser(
        "run", help="one arm on a block's data, evaluated on the block's seeds",
        description="Run one route from the approved starting point on a block's data — residual-zero (δa = 0 "
                    "must reproduce the baseline), calibration (a bounded touch probe re-identifies the fixture "
                    "pose), tuning (CMA-ES over the card's admissible controller and skill parameters), dataset "
                    "(BC residual on the demos plus the person's corrections of the baseline, collected on seeds of "
                    "their own), offline (IQL and CQL on the same) or offline-replay (the same on the online block's replay: RL-dependent, never a "
                    "cheaper alternative) — evaluate it on the baseline's evaluation seeds, and print its "
                    "success, cost and ΔV against the block's baseline. Writes OUT/arms/<arm>/arm.json and "
                    "OUT/eval/<arm>/*.mcap; `hil report` puts every arm in the attribution table.")
    run.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                     help="override a value of RUN_DIR's frozen config, e.g. --set block.eval_episodes=50")
    run.add_argument("route", choices=ROUTE_NAMES, help="the route to run: " + "; ".join(
        f"{n}: {ROUTES[n].changes}" for n in ROUTE_NAMES))
    run.add_argument("--run", type=Path, required=True, metavar="RUN_DIR", help="a block folder (config, card, data)")
    run.add_argument("--out", type=Path, default=None,
                     help="where the arm's records go (default: RUN_DIR, refused once its evidence is sealed)")
    run.add_argument("--card", type=Path, default=None, help="card with the arm plan (default: RUN_DIR/card.toml)")
    run.add_argument("--seed", type=int, default=0, help="the route's own seed (CMA-ES, network init)")
    run.set_defaults(handler=_arm_run)
