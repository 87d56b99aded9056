"""The `hil` command. Each subcommand's --help says what it does and what it writes.

Config: every subcommand takes `--config FILE.toml` (the typed `HilConfig`) and any
number of `--set key.path=value` overrides, e.g. `--set cell.slice=tight-offset`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict
from pathlib import Path

from hil.proc import add_config_arguments as _add_config_args

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hil",
        description="Human-in-the-loop online RL harness for a simulated robot insertion cell.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Subcommands:\n"
               "  block run     a training block under an experiment card, ending in a report and a verdict\n"
               "  cell check    validate the MuJoCo cell and report the nominal skill's success per slice\n"
               "  cell slices   list the slices and parameters of the randomization manifest\n"
               "  demos record  record nominal-skill demos to MCAP, one file per episode\n"
               "  bc train      train the behaviour-cloning baseline from demos\n"
               "  eval          evaluator success of a policy file (or the skill) per slice, with 95% CIs\n"
               "  actor         one actor process (the launcher starts these)\n"
               "  learner       the learner process (the launcher starts it)\n"
               "  report        regenerate a block's report (verdict, budget, ΔV) from its MCAP files\n"
               "  card sign     sign an experiment card as one of its owners\n"
               "  card verify   check every owner's signature on a card (exit 1 if a block would refuse it)\n"
               "  card keygen   make an owner's key pair and trust it for that role on this machine\n"
               "  card history  a card's recorded changes and the blocks its earlier versions ran\n"
               "  trial review  sign a bounded-trial card as its reviewer\n"
               "  arm run       one cheaper arm (residual-zero, calibration, tuning, dataset, offline) on a block\n"
               "  reward collect    labeled front/wrist frames for the success classifier\n"
               "  reward train      train the classifier; threshold for the target false-positive rate\n"
               "  reward challenge  the false-positive challenge set; admits or refuses the classifier\n"
               "  vision pretrain   pretrain and freeze the image encoder of vision blocks\n"
               "  vision show       an encoder file's sha256 and manifest\n"
               "  operator      attach a supervisor to an actor: scripted, teleop (pygame) or stub\n"
               "  export lerobot  a block's demos and interventions as a LeRobotDataset (v3.0)\n",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    from hil.app.commands import add_commands

    add_commands(sub, _add_config_args)
    cell = sub.add_parser("cell", help="the MuJoCo insertion cell (hil/InsertionCell-v0)",
                          description="Inspect and validate the MuJoCo insertion cell.")
    cell_sub = cell.add_subparsers(dest="cell_command", required=True, metavar="ACTION")

    check = cell_sub.add_parser(
        "check", help="env checker, determinism, tracking, and the nominal skill's success table",
        description="Run gymnasium's env checker, the seeded-reset determinism check and the controller "
                    "tracking check, then the nominal skill (through the safety projection) on each slice. "
                    "Prints a success table with 95% Wilson intervals. Exits 1 when a check fails: "
                    "API, determinism, tracking, nominal-slice success below --min-nominal-success, or the "
                    "failure slice not measurably below the nominal slice.")
    _add_config_args(check)
    check.add_argument("--episodes", type=int, default=50, help="episodes per slice (default 50)")
    check.add_argument("--slices", default="loose,nominal,tight,tight-offset",
                       help="comma-separated slice names (default: the three clearance bins and the failure "
                            "slice, loose,nominal,tight,tight-offset)")
    check.add_argument("--failure-slice", default="tight-offset",
                       help="slice where the skill must fail measurably more than on 'nominal'")
    check.add_argument("--min-nominal-success", type=float, default=0.9,
                       help="required success rate on the 'nominal' slice (default 0.9)")
    check.add_argument("--json", type=Path, default=None, help="also write the results as JSON to this path")
    check.add_argument("--privileged", action="store_true",
                       help="also run the privileged strategy (the skill told how each part truly sits in the "
                            "gripper) on the slices with a part tolerance: proof that such a slice is solvable, "
                            "never a baseline or an arm")

    slices = cell_sub.add_parser("slices", help="list slices and manifest parameters",
                                 description="Print the randomization manifest: parameters and named slices.")
    _add_config_args(slices)
    return parser


def _progress(name: str, i: int, n: int, k: int) -> None:
    """One updating line on a terminal; one line per finished slice otherwise (CI logs)."""
    if sys.stderr.isatty():
        end = "\n" if i == n else ""
        print(f"\r  {name:<16} {i:>4}/{n} episodes, {k} successes", end=end, file=sys.stderr, flush=True)
    elif i == n or i % 50 == 0:
        print(f"  {name:<16} {i:>4}/{n} episodes, {k} successes", file=sys.stderr, flush=True)


def _print_row(r, label: str) -> None:
    """One line of the success table: label, rate, Wilson interval, mean steps, outcomes."""
    outcomes = ", ".join(f"{k} {v}" for k, v in sorted(r.reasons.items()))
    print(f"{label:<16} {r.rate:>8.3f} {f'[{r.ci95[0]:.3f}, {r.ci95[1]:.3f}]':>15} {r.mean_steps:>6.1f}  {outcomes}")


def _cell_check(args) -> int:
    from hil.cell.check import binomial_gap_ok, check_api, check_determinism, check_tracking, success_table
    from hil.config import load_config

    cfg = load_config(args.config, args.overrides).cell
    if args.episodes < 1:
        print("hil cell check: --episodes must be at least 1", file=sys.stderr)
        return 2
    slices = [s.strip() for s in args.slices.split(",") if s.strip()]
    from hil.cell.randomization import load_manifest

    manifest = load_manifest(cfg.manifest or None)
    for s in slices + [args.failure_slice]:
        manifest.slice(s)
    t0 = time.perf_counter()
    checks = []
    for fn in (check_api, check_determinism, check_tracking):
        result = fn(cfg)
        checks.append(result)
        print(f"[{'ok' if result.ok else 'FAIL'}] {result.name}: {result.detail}")
    print(f"nominal skill, {args.episodes} episodes per slice, sampling={cfg.sampling}:", file=sys.stderr)
    table = success_table(cfg, slices, args.episodes, progress=_progress)
    print(f"{'slice':<16} {'success':>8} {'95% CI':>15} {'steps':>6}  outcomes")
    for r in table:
        _print_row(r, r.slice)
    by_name = {r.slice: r for r in table}
    parted = [s for s in slices if manifest.slice(s).part_tolerance]
    if args.privileged and parted:
        print(f"privileged strategy (reads the simulator's part offset; proof of solvability only), "
              f"{args.episodes} episodes per slice:", file=sys.stderr)
        for r in success_table(cfg, parted, args.episodes, progress=_progress, privileged=True):
            table.append(r)
            _print_row(r, r.slice + " (priv.)")
    elif args.privileged:
        print("hil cell check: --privileged: none of the slices has a part tolerance", file=sys.stderr)
    if "nominal" in by_name:
        nominal = by_name["nominal"]
        checks.append(_verdict("nominal_success", nominal.rate >= args.min_nominal_success,
                               f"{nominal.rate:.3f} >= {args.min_nominal_success}"))
        if args.failure_slice in by_name and args.failure_slice != "nominal":
            fail = by_name[args.failure_slice]
            checks.append(_verdict("failure_slice_gap", binomial_gap_ok(nominal, fail),
                                   f"{args.failure_slice} {fail.rate:.3f} measurably below nominal {nominal.rate:.3f}"))
    for c in checks[3:]:
        print(f"[{'ok' if c.ok else 'FAIL'}] {c.name}: {c.detail}")
    ok = all(c.ok for c in checks)
    print(f"cell check {'passed' if ok else 'FAILED'} in {time.perf_counter() - t0:.1f} s")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        payload = {"ok": ok, "checks": [asdict(c) for c in checks],
                   "slices": [{**asdict(r), "rate": r.rate} for r in table], "config": asdict(cfg)}
        args.json.write_text(json.dumps(payload, indent=2))
        print(f"wrote {args.json}")
    return 0 if ok else 1


def _verdict(name: str, ok: bool, detail: str):
    from hil.cell.check import CheckResult

    return CheckResult(name, ok, detail)


def _calibration_mm(sigma) -> str:
    """A calibration level's 1σ (x, y in m, yaw in rad) in the units a person reads: mm and mrad."""
    x, y, yaw = sigma
    return f"x {x * 1000:.2g} mm, y {y * 1000:.2g} mm, yaw {yaw * 1000:.3g} mrad"


def _cell_slices(args) -> int:
    from hil.cell.randomization import load_manifest
    from hil.config import load_config

    cfg = load_config(args.config, args.overrides).cell
    m = load_manifest(cfg.manifest or None)
    print(f"manifest: {m.source}")
    print(f"{'parameter':<18} {'unit':>4} {'nominal':>9} {'σ meas.':>9} {'ext.':>9} {'dist.':>10}  {'train band':>22}  stress")
    for p in m.params.values():
        band = f"[{p.band[0]:.4g}, {p.band[1]:.4g}]"
        print(f"{p.name:<18} {p.unit or '?':>4} {p.nominal:>9.4g} {p.uncertainty:>9.4g} {p.extension:>9.4g} "
              f"{p.distribution:>10}  {band:>22}  [{p.stress[0]:.4g}, {p.stress[1]:.4g}]")
    print("slices:")
    for s in m.slices.values():
        print(f"  {s.name:<16} clearance {s.clearance_bin} ({m.clearance_bins[s.clearance_bin] * 1000:.1f} mm), "
              f"calibration error σ {s.calibration_level} ({_calibration_mm(m.calibration_levels[s.calibration_level])})"
              + (f", part {s.part_tolerance}" if s.part_tolerance else ""))
    return 0


def main(argv: list[str] | None = None) -> int:
    from hil.config import ConfigError

    argv = sys.argv[1:] if argv is None else argv
    passthrough = {"actor": "hil.actors.process", "learner": "hil.learner.process", "operator": "hil.operator.process"}
    if argv and argv[0] in passthrough:  # process commands own their arguments (and --help)
        import importlib

        return importlib.import_module(passthrough[argv[0]]).main(argv[1:])
    args = build_parser().parse_args(argv)
    handlers = {("cell", "check"): _cell_check, ("cell", "slices"): _cell_slices}
    try:
        if hasattr(args, "handler"):
            return args.handler(args)
        return handlers[(args.command, getattr(args, "cell_command", None))](args)
    except ConfigError as exc:
        print(f"hil: config error: {exc}", file=sys.stderr)
        return 2
    except (OSError, ValueError) as exc:  # a path, a file or a value the user gave: one line, no traceback
        if os.environ.get("HIL_DEBUG"):
            raise
        what = f"{exc.strerror}: {exc.filename}" if isinstance(exc, OSError) and exc.filename else str(exc)
        print(f"hil: error: {what} (HIL_DEBUG=1 shows the traceback)", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("hil: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
