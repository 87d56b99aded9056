"""Diagnose data and action semantics first: before any training budget is spent on an
action-chunking baseline, the block asks whether its failure is one of its own settings.

- **Stale chunks.** The approved checkpoint on the failure slice with its execution horizon
  shortened (halved down to re-planning every step). If a shorter horizon meets the KPI, the
  failure was the chunks going stale in open loop: NO_RL, "shorten the executed horizon",
  costed by the measured change in inference time per control step and in cycle time.
- **Action semantics.** The action frame, scales and control rate the demos were recorded with
  (the checkpoint's manifest) against the cell's. A mismatch is evaluated with the actions
  converted into the cell's semantics (`actor.chunk_rescale`); if that meets the KPI: NO_RL,
  "convert the actions". A mismatch the conversion does not cure is reported and training goes on.

Evaluations go under OUT/diagnosis/<probe>/, on the baseline's evaluation seeds; the record
is OUT/diagnosis/chunks.json, which the report and the verdict read.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

from hil.config import HilConfig

__all__ = ["diagnose_chunks", "diagnosis_of", "no_rl_reason", "DIAGNOSIS_FILE", "shorter_horizons"]

DIAGNOSIS_FILE = Path("diagnosis") / "chunks.json"


def shorter_horizons(horizon: int) -> list[int]:
    """The horizons tried below `horizon`: halved each time, ending at 1 (re-plan every step)."""
    out, h = [], horizon
    while h > 1:
        h = max(1, h // 2)
        out.append(h)
    return out


def _load(folder: Path) -> dict:
    """Success, steps, and inference per control step of an evaluation folder."""
    from hil.records import read_episode

    steps = n = k = replans = 0
    latency = 0.0
    for f in sorted(folder.glob("ep-*.mcap")):
        rows, rec = read_episode(f)
        n += 1
        k += bool(rec and rec["success"])
        steps += len(rows)
        replans += sum(r.get("chunk_latency_s", 0.0) > 0 for r in rows)
        latency += sum(r.get("chunk_latency_s", 0.0) for r in rows)
    return {"episodes": n, "rate": k / max(1, n), "mean_steps": steps / max(1, n),
            "replans_per_step": replans / max(1, steps), "inference_ms_per_step": 1000.0 * latency / max(1, steps)}


def _mismatch(semantics: dict, cell) -> dict:
    mine = {"frame": "world", "scale_pos_m": cell.action.scale_pos_m, "scale_yaw_rad": cell.action.scale_yaw_rad,
            "control_hz": cell.control_hz}
    return {k: {"recorded": semantics.get(k), "executed": v} for k, v in mine.items()
            if k in semantics and semantics[k] != v}


def _inference_backend() -> dict:
    """Where this host runs the chunk policy: the compiled kernel or numpy, and why."""
    from hil.chunk_native import kernel_status, load_kernel

    lib = load_kernel()
    status = kernel_status()
    backend = ("the C kernel hil/chunk_kernel.c built for this host" if lib is not None
               else f"numpy, {status.get('why', 'no kernel')}")
    return {"backend": backend, **status}


def diagnose_chunks(cfg: HilConfig, card, approved: dict, out: Path, echo=print) -> dict:
    """Run the probes for an ACT baseline (`approved` from hil.budgets.approval) and write the record."""
    from hil.actors.evaluate import evaluate
    from hil.seeds import seed_range

    out = Path(out)
    kpi, n, slice_name = card.thresholds.kpi_success, card.eval_episodes, card.failure_slice
    period = 1.0 / cfg.cell.control_hz
    base = _load(out / "eval" / "baseline")
    record: dict = {"kpi": kpi, "episodes": n, "baseline": {"horizon": approved["horizon"], **base},
                    "horizons": [], "stale": None, "semantics": None, "inference": _inference_backend()}
    echo(f"diagnosis: chunk inference {base['inference_ms_per_step']:.2f} ms per control step on the failure "
         f"slice, in {record['inference']['backend']}")
    run = replace(cfg, actor=replace(cfg.actor, mode="nominal"))

    def probe(name: str, run_cfg: HilConfig) -> dict:
        folder = out / "diagnosis" / name
        evaluate(cfg, approved["file"], slice_name, n, seed_range("evaluation").start, folder, run_cfg=run_cfg)
        return _load(folder)

    for h in shorter_horizons(approved["horizon"]):
        row = {"horizon": h, **probe(f"horizon-{h}", replace(run, actor=replace(run.actor, chunk_horizon=h)))}
        record["horizons"].append(row)
        echo(f"diagnosis: execution horizon {h}: success {row['rate']:.2f} (baseline at {approved['horizon']}: "
             f"{base['rate']:.2f}), inference {row['inference_ms_per_step']:.2f} ms per step")
        if row["rate"] >= kpi:
            record["stale"] = {
                "horizon": h, "rate": row["rate"], "from_horizon": approved["horizon"], "from_rate": base["rate"],
                "inference_ms_per_step": row["inference_ms_per_step"] - base["inference_ms_per_step"],
                "replans_per_step": row["replans_per_step"] - base["replans_per_step"],
                "cycle_s": (row["mean_steps"] - base["mean_steps"]) * period}
            break
    mismatch = _mismatch(approved.get("action_semantics", {}), cfg.cell)
    if mismatch and record["stale"] is None:
        row = probe("semantics", replace(run, actor=replace(run.actor, chunk_rescale=True)))
        record["semantics"] = {"mismatch": mismatch, "converted": row, "fixed": row["rate"] >= kpi}
        echo(f"diagnosis: action semantics differ ({', '.join(mismatch)}); converted: success {row['rate']:.2f}")
    elif mismatch:
        record["semantics"] = {"mismatch": mismatch, "converted": None, "fixed": False}
    path = out / DIAGNOSIS_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=1))
    return record


def diagnosis_of(run_dir: Path) -> dict | None:
    f = Path(run_dir) / DIAGNOSIS_FILE
    return json.loads(f.read_text()) if f.is_file() else None


def no_rl_reason(d: dict | None) -> str | None:
    """The NO_RL reason a diagnosis gives, or None when it found nothing that meets the KPI."""
    if not d:
        return None
    st = d.get("stale")
    if st:
        return (f"stale chunks — shorten the executed horizon: at {st['horizon']} steps per chunk (from "
                f"{st['from_horizon']}) the approved checkpoint succeeds {st['rate']:.2f} (from {st['from_rate']:.2f}) "
                f"≥ the KPI {d['kpi']:.2f}, for {st['inference_ms_per_step']:+.2f} ms of inference per control step "
                f"({st['replans_per_step']:+.2f} re-plans per step) and {st['cycle_s']:+.2f} s of cycle time per episode")
    sem = d.get("semantics")
    if sem and sem.get("fixed"):
        what = ", ".join(f"{k} {v['recorded']} recorded, {v['executed']} executed" for k, v in sem["mismatch"].items())
        return (f"action semantics — the demos' actions mean something else in this cell ({what}): converted, the "
                f"approved checkpoint succeeds {sem['converted']['rate']:.2f} ≥ the KPI {d['kpi']:.2f}; "
                "convert its actions (actor.chunk_rescale), RL is not needed")
    return None
