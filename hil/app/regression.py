"""Stage B, the regression: baseline and candidate on the same seeds, on the failure slice
under each held-out stress factor alone and on every other slice of the manifest
(DIR/eval-stages/B/<slice>/<arm>/), in batches of `thresholds.regression_batch` until the
paired difference settles non-inferiority either way or `thresholds.regression_episodes`
per arm are spent.

The baseline's batches depend on nothing that training produces. With the arms beside
training, `start_baseline_batches` queues every batch the stage could ask for in the same
niced workers (after the arms; every run's first batch first), into DIR/ahead/B/;
`stop_baseline_batches` drops those not started when training ends; when the stage reaches a
batch it moves those files into place and runs only the candidate's batch, split over two
processes. An
episode's record depends only on its seed (and on no action missing Π_C's wall-clock
deadline, where or whenever it runs), so the files are the ones the stage would have written
itself (tested); the batches the stopping rule never reached are deleted.
"""

from __future__ import annotations

import os
import shutil
import time
from concurrent.futures import Future
from dataclasses import replace
from pathlib import Path

from hil.seeds import seed_range

__all__ = ["AHEAD_DIR", "regression", "start_baseline_batches", "stop_baseline_batches", "stage_b_runs"]

AHEAD_DIR = "ahead/B"  # in the block's folder, while Stage B has not used them


def stage_b_runs(s) -> list[tuple[str, str, str, float]]:
    """(folder, slice, sampling, margin) per run: each stress factor on the failure slice, then
    every other slice of the manifest (slices with a part tolerance hold other parts: only a
    card whose failure slice has one is regressed on them)."""
    from hil.budgets.stage_b import stress_folder
    from hil.cell.randomization import STRESS_FACTORS, load_manifest

    th = s.card.thresholds
    manifest = load_manifest(s.cfg.cell.manifest or None)
    failure = s.card.failure_slice
    parted = bool(manifest.slice(failure).part_tolerance) if failure in manifest.slices else False
    others = [n for n, spec in manifest.slices.items() if n != failure and (parted or not spec.part_tolerance)]
    return ([(stress_folder(failure, f), failure, f"stress:{f}", th.stress_margin) for f in STRESS_FACTORS]
            + [(n, n, s.cfg.cell.sampling, th.regression_margin) for n in others])


def _batches(s):
    """(folder, slice, sampling, done, n) for every batch up to the cap, every run's first batch
    first (the stopping rule may need no second: what training leaves time for is the likeliest)."""
    th = s.card.thresholds
    runs = stage_b_runs(s)
    for done in range(0, th.regression_episodes, th.regression_batch):
        for folder, slice_name, sampling, _ in runs:
            yield folder, slice_name, sampling, done, min(th.regression_batch, th.regression_episodes - done)


def _call(s, policy: str, sampling: str, slice_name: str, done: int, n: int, out: Path):
    from hil.actors.evaluate import evaluate

    run_cfg = replace(s.cfg, cell=replace(s.cfg.cell, sampling=sampling))
    seed0 = seed_range("regression").start
    return evaluate, (run_cfg, policy, slice_name, n, seed0 + done, out), {"episode0": done}


def start_baseline_batches(s):
    """The stage before training: queue Stage B's baseline batches in the workers that run the
    arms beside training (none without them, on a stock Gymnasium env or on a resume)."""
    from hil import ENV_ID

    flight = s.arms_in_flight
    if flight is None or not flight.beside_training or s.cfg.actor.env_id != ENV_ID:
        return s
    pool, ahead = flight.pools[0], {}
    for folder, slice_name, sampling, done, n in _batches(s):
        fn, args, kwargs = _call(s, s.card.baseline, sampling, slice_name, done, n,
                                 s.out / AHEAD_DIR / folder / f"{done:06d}")
        ahead[(folder, done)] = pool.submit(fn, *args, **kwargs)
    s.echo(f"Stage B: the baseline's {len(ahead)} batches queued beside training, after the arms")
    return replace(s, stage_b_ahead=ahead)


def stop_baseline_batches(s):
    """The stage after training: the queued batches not started yet are dropped (after training
    they would only compete with the block's own evaluations; the stage runs what it needs)."""
    ahead = getattr(s, "stage_b_ahead", None) or {}
    dropped = sum(future.cancel() for future in ahead.values())
    if dropped:
        s.echo(f"Stage B: {len(ahead) - dropped} of the baseline's batches ran beside training, {dropped} dropped")
    return replace(s, stage_b_ahead={k: f for k, f in ahead.items() if not f.cancelled()}) if ahead else s


def _take_ahead(future: Future | None, src: Path, dest: Path) -> bool:
    """Move a batch run ahead into `dest`; False when there is none to take (not queued, never
    started, or failed: the stage runs it itself)."""
    if future is None or future.cancel():
        return False
    try:
        future.result()  # already running or done: waiting is shorter than starting again
    except Exception:  # noqa: BLE001 - a worker that died: run the batch here instead
        return False
    dest.mkdir(parents=True, exist_ok=True)
    for f in sorted(src.glob("ep-*.mcap")):
        os.replace(f, dest / f.name)
    return True


def regression(s):
    """Stage B (see the module's doc)."""
    from hil.app.beside import both, evaluate_split
    from hil.app.block_state import not_the_cell, with_eval_worker
    from hil.budgets.stage_b import STAGE_B_DIR, settled
    from hil.cell.randomization import STRESS_FACTORS

    if not s.candidate_file or not_the_cell(s, "Stage B (the cell's slices and stress factors)"):
        return s
    th = s.card.thresholds
    runs = stage_b_runs(s)
    s.echo(f"Stage B: {len(STRESS_FACTORS)} stress factors on {s.card.failure_slice} and "
           f"{len(runs) - len(STRESS_FACTORS)} other slices, baseline and candidate on the same seeds, "
           f"{th.regression_batch} at a time up to {th.regression_episodes} (simulation) ...")
    s = with_eval_worker(s)
    ahead = dict(getattr(s, "stage_b_ahead", None) or {})
    t0, spent, taken = time.monotonic(), 0, 0
    for folder, slice_name, sampling, margin in runs:
        done = 0
        while done < th.regression_episodes and not (done and settled(s.out / STAGE_B_DIR / folder, margin)):
            n = min(th.regression_batch, th.regression_episodes - done)
            dest = s.out / STAGE_B_DIR / folder
            baseline = _call(s, s.card.baseline, sampling, slice_name, done, n, dest / "baseline")
            candidate = _call(s, s.candidate_file, sampling, slice_name, done, n, dest / "candidate")
            if _take_ahead(ahead.pop((folder, done), None), s.out / AHEAD_DIR / folder / f"{done:06d}",
                           dest / "baseline"):
                taken += 1
                _, args, kwargs = candidate  # as `evaluate(*args, **kwargs)`, over two processes
                evaluate_split(s.eval_worker, *args, episode0=kwargs["episode0"])
            else:  # the pair side by side: the batch settles when both are in
                both(s.eval_worker, baseline, candidate)
            done += n
        spent += 2 * done
    for future in ahead.values():  # batches the stopping rule never reached: dropped, or let finish
        if not future.cancel():  # (a running one writes into the folder about to be removed)
            future.exception()
    shutil.rmtree(s.out / AHEAD_DIR, ignore_errors=True)
    s.echo(f"Stage B: {spent} episodes in {time.monotonic() - t0:.0f} s"
           + (f" ({taken} of the baseline's batches run beside training)" if taken else ""))
    return replace(s, stage_b_ahead=None)
