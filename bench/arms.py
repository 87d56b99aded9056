"""Each cheaper arm's success and cost on the failure slice, over several seeds of the
route's own randomness, and its wall-clock — on a finished block's data (its frozen
config and card, demos, replay and baseline evaluation).

    python bench/arms.py RUN_DIR [--seeds 1,2,3] [--routes calibration,tuning,dataset,offline]

The records go to a scratch folder (never into RUN_DIR). Seeds change CMA-ES's seed and the
networks' initialization; the evaluation seeds stay the block's, so rows compare with its
baseline and RL candidate. The probe and residual zero use no randomness: their rows repeat.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import hil  # noqa: F401

from hil.budgets.arms.runners import ArmContext, run_arm
from hil.budgets.arms.table import route_cost
from hil.budgets.card import load_card
from hil.budgets.ledger import costs_of, delta_v
from hil.budgets.report import arm_stats
from hil.config import load_config


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--routes", default="calibration,tuning,dataset,offline")
    args = ap.parse_args()
    run = args.run_dir
    cfg, card = load_config(run / "config.toml"), load_card(run / "card.toml")
    period, peak = 1.0 / cfg.cell.control_hz, card.thresholds.peak_force_n
    base = arm_stats(sorted((run / "eval" / "baseline").glob("*.mcap")), peak, period)
    rows = []
    for name, folder in (("baseline", "baseline"), ("online-rl (the block's)", "candidate")):
        st = arm_stats(sorted((run / "eval" / folder).glob("*.mcap")), peak, period)
        if st["episodes"]:
            print(f"{name}: {st['rate']:.3f} [{st['ci95'][0]:.3f}, {st['ci95'][1]:.3f}] (n={st['episodes']})")
    scratch = Path(tempfile.mkdtemp(prefix="hil-bench-arms-"))
    for seed in (int(s) for s in args.seeds.split(",")):
        ctx = ArmContext(run, scratch / f"seed-{seed}", cfg, card, lambda line: None, seed)
        for route in args.routes.split(","):
            t0 = time.monotonic()
            for rec in run_arm(ctx, route):
                wall = time.monotonic() - t0
                if rec["status"] != "ok":
                    rows.append((rec["name"], seed, None, None, None, wall, rec["reason"]))
                    continue
                st = arm_stats(sorted((ctx.out / rec["eval"]).glob("*.mcap")), peak, period)
                st = {**st, "mean_episode_s": st["mean_episode_s"] + rec.get("extra_cycle_s", 0.0)}
                ledger = delta_v(card, base, st, costs_of(rec["costs"]))
                rows.append((rec["name"], seed, st["rate"], route_cost(ledger), ledger["total"], rec["wall_s"], ""))
                print(f"  {rec['name']:<14} seed {seed}: success {st['rate']:.3f}, cost {route_cost(ledger):8.1f}, "
                      f"ΔV {ledger['total']:+8.0f}, {rec['wall_s']:6.1f} s", flush=True)
    print(f"\nfailure slice {card.failure_slice}, {card.eval_episodes} evaluation episodes, baseline {base['rate']:.3f}; "
          f"cost and ΔV in {card.delta_v.unit}")
    print(f"{'arm':<14} {'success (mean, min–max)':>26} {'cost':>9} {'ΔV':>9} {'wall s':>8}  failed")
    for name in dict.fromkeys(r[0] for r in rows):
        mine = [r for r in rows if r[0] == name]
        ok = [r for r in mine if r[2] is not None]
        if not ok:
            print(f"{name:<14} {'—':>26} {'—':>9} {'—':>9} {'—':>8}  {len(mine)}: {mine[0][6]}")
            continue
        rates = [r[2] for r in ok]
        print(f"{name:<14} {statistics.mean(rates):>10.3f} ({min(rates):.3f}–{max(rates):.3f})    "
              f"{statistics.mean(r[3] for r in ok):>9.1f} {statistics.mean(r[4] for r in ok):>+9.0f} "
              f"{statistics.mean(r[5] for r in ok):>8.1f}  {len(mine) - len(ok)}")
    print(f"records: {scratch}")


if __name__ == "__main__":
    main()
