"""The HIL advantage: matched supervised and unsupervised blocks on the failure slice.

For each seed, two real blocks (`hil block run`, the block config given: by default the main
job's, `--config hil/configs/part-tolerance.toml` for the part-askew experiment; its card names
the failure slice) that differ only
in `operator.mode`: "scripted" (the supervisor preset given, default the person) against
"none". Same demos (recorded once), same seeds, same settings. Every milestone's checkpoint
(1/8, 1/4, 1/2 and all of --steps: 2.5 k, 5 k, 10 k and 20 k at the default 20 k) is
evaluated *unsupervised* on the same 200 seeded episodes (700 000 onwards).

Printed per milestone: success of each arm (mean over seeds), the gap with its 95 % interval
(pooled over seeds: Newcombe's interval of the difference), and for the supervised arm the
intervention rate by fifth of the block, its trend, human minutes, takeovers per episode and
the saturated-label fraction.

    python bench/hil_advantage.py [--config hil/configs/block.toml] [--seeds 3] [--steps 20000] [--preset person|oracle]
                                  [--eval-episodes 200] [--out bench-out/hil] [--reuse]
                                  [--supervised-set learner.interventions_to_demo=false --tag no-demo]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import hil  # noqa: F401

from hil.actors.evaluate import evaluate, record_demos
from hil.config import load_config
from hil.stats import gain_interval

EVAL_SEED0 = 700_000
CONFIG = Path(__file__).resolve().parent.parent / "hil" / "configs" / "block.toml"


def experiment(config: Path) -> tuple[Path, str]:
    """(the card, its failure slice) of a block config: its `block.card`, else the default card."""
    from hil.budgets.card import DEFAULT_CARD, load_card

    named = load_config(config).block.card
    card = Path(named) if named else DEFAULT_CARD
    if not card.is_absolute():
        card = Path(__file__).resolve().parent.parent / card
    return card, load_card(card).failure_slice


def _card(out: Path, steps: int, source: Path) -> Path:
    """The config's card, signed again, for this bench's blocks (bench/_cards.py); nothing halts them."""
    from _cards import bench_card

    return bench_card(source, out, steps, supervision="100000.0", correction="100000.0", human_minutes="100000.0")


def run_pair(seed: int, out: Path, demos: Path, steps: int, preset: str, reuse: bool,
             supervised_sets: list[str] = (), tag: str = "supervised", config: Path = CONFIG) -> dict:
    from hil.app.block import run_block

    card = _card(out, steps, experiment(config)[0])
    dirs = {}
    for arm, mode in (("supervised", "scripted"), ("unsupervised", "none")):
        run_dir = out / f"{tag if arm == 'supervised' else arm}-{seed}"
        dirs[arm] = run_dir
        if reuse and (run_dir / "summary.json").exists():
            continue
        print(f"seed {seed}: {arm} block ({steps} steps) ...", flush=True)
        run_block(config, run_dir, [f"operator.mode={mode}", f'operator.supervisor.preset="{preset}"',
                                    f"block.total_env_steps={steps}", f"block.demos={demos}", f"block.seed={seed}",
                                    f"learner.seed={seed}", "block.select_checkpoints=1",
                                    *(supervised_sets if arm == "supervised" else ())],
                  echo=lambda *a: None, card_path=card)
    return dirs


def milestone_rows(run_dir: Path, steps: int, episodes: int, slice_name: str) -> list[dict]:
    from hil.policy import load_policy

    cfg = load_config(run_dir / "config.toml")
    policies = sorted((run_dir / "learner" / "checkpoints").glob("policy-*.safetensors"))
    info = [(p, load_policy(p)[2].get("transitions", 0)) for p in policies]
    rows = []
    for m in sorted({int(steps * f) for f in (0.125, 0.25, 0.5, 1.0)}):
        path, at = ([x for x in info if x[1] >= m] or info[-1:])[0]
        r = evaluate(cfg, str(path), slice_name, episodes, seed0=EVAL_SEED0)  # unsupervised: no operator here
        rows.append({"milestone": m, "env_steps": at, "successes": r.successes, "episodes": r.episodes})
    return rows


def supervision(run_dir: Path) -> dict:
    summary = json.loads((run_dir / "summary.json").read_text())
    iv = summary["interventions"]
    episodes = sum(r["episodes"] for r in iv["by_steps"]) or 1
    # The supervisor's minutes: the whole shift (cell time, corrections happen inside it) and its
    # rests; reset minutes are the reset owner's and come with or without a supervisor.
    human_min = (summary["cell_time_s"] + iv.get("fatigue_rest_s", 0.0)) / 60.0
    return {"rate_by_fifth": [r["rate"] for r in iv["by_steps"]], "trend": iv["trend"], "rate": iv["rate"],
            "takeovers_per_episode": iv["takeovers"] / episodes, "human_min": human_min,
            "correction_min": summary["human_time_s"].get("supervisor", 0.0) / 60.0,
            "reset_min": summary["human_time_s"].get("reset", 0.0) / 60.0,
            "saturated_fraction": iv.get("saturated_fraction", 0.0)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", type=Path, default=CONFIG, help="block config (its card names the failure slice)")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--preset", default="person", choices=("person", "oracle"))
    ap.add_argument("--eval-episodes", type=int, default=200)
    ap.add_argument("--out", type=Path, default=Path("bench-out/hil"))
    ap.add_argument("--reuse", action="store_true", help="evaluate the finished blocks under --out, train nothing")
    ap.add_argument("--supervised-set", action="append", default=[], metavar="KEY=VALUE",
                    help="a config override for the supervised blocks only (a learner treatment of interventions)")
    ap.add_argument("--tag", default="supervised", help="folder prefix of the supervised blocks (a variant's name)")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    _, slice_name = experiment(args.config)
    demos = args.out / "demos"
    if not demos.exists():
        print(f"recording 20 nominal-skill demos on {slice_name} (shared by every block) ...", flush=True)
        cfg = load_config(args.config, [f"cell.slice={slice_name}"])
        record_demos(cfg, demos, 20, only_success=True, seed=777)
    by_arm: dict[str, dict[int, list]] = {"supervised": {}, "unsupervised": {}}
    sup = []
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        dirs = run_pair(seed, args.out, demos, args.steps, args.preset, args.reuse, args.supervised_set, args.tag,
                        args.config)
        for arm, run_dir in dirs.items():
            for row in milestone_rows(run_dir, args.steps, args.eval_episodes, slice_name):
                by_arm[arm].setdefault(row["milestone"], []).append(row)
        sup.append(supervision(dirs["supervised"]))
        print(f"seed {seed}: supervised {sup[-1]}", flush=True)
    print(f"\nHIL advantage on {slice_name} ({args.preset} supervisor), {args.seeds} seeds, "
          f"{args.eval_episodes} shared episodes:")
    print("| env steps | supervised | unsupervised | gap [95 %] |\n|---|---|---|---|")
    table = []
    for m in sorted(by_arm["supervised"]):
        s_rows, u_rows = by_arm["supervised"][m], by_arm["unsupervised"][m]
        ks, ns = sum(r["successes"] for r in s_rows), sum(r["episodes"] for r in s_rows)
        ku, nu = sum(r["successes"] for r in u_rows), sum(r["episodes"] for r in u_rows)
        lo, hi = gain_interval(ks, ns, ku, nu)
        table.append({"milestone": m, "supervised": ks / ns, "unsupervised": ku / nu, "gap": ks / ns - ku / nu,
                      "ci95": [lo, hi], "per_seed": {"supervised": [r["successes"] / r["episodes"] for r in s_rows],
                                                     "unsupervised": [r["successes"] / r["episodes"] for r in u_rows]}})
        print(f"| {m} | {ks / ns:.3f} | {ku / nu:.3f} | {ks / ns - ku / nu:+.3f} [{lo:+.3f}, {hi:+.3f}] |")
    fifths = [sum(x["rate_by_fifth"][i] for x in sup) / len(sup) for i in range(min(len(x["rate_by_fifth"]) for x in sup))]
    print("\nsupervised blocks: intervention rate by fifth " + " / ".join(f"{r:.3f}" for r in fifths)
          + "; trends " + ", ".join(x["trend"]["direction"] for x in sup)
          + f"; supervisor min per block {sum(x['human_min'] for x in sup) / len(sup):.1f} (of which corrections "
            f"{sum(x['correction_min'] for x in sup) / len(sup):.1f}; reset owner {sum(x['reset_min'] for x in sup) / len(sup):.1f})"
          + f"; takeovers/episode {sum(x['takeovers_per_episode'] for x in sup) / len(sup):.3f}"
          + f"; saturated labels {sum(x['saturated_fraction'] for x in sup) / len(sup):.1%}")
    (args.out / "hil_advantage.json").write_text(json.dumps({"table": table, "supervision": sup,
                                                            "preset": args.preset, "steps": args.steps,
                                                            "config": str(args.config), "slice": slice_name}, indent=1))


if __name__ == "__main__":
    main()
