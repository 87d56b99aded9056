"""The block's stages for the cheaper arms (`[arms]` in the card): after training, every
pre-registered route runs on the block's data (`hil.budgets.arms.runners`), in worker
processes beside the candidate's evaluations (`start_arms`, `finish_arms`), and is scored
like the RL candidate (`hil.budgets.arms.table`). `hil arm run ROUTE --run DIR` runs one on
its own.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, replace
from pathlib import Path

from hil.app.console import progress
from hil.budgets.arms.runners import ArmContext, failed_record, run_arm, write_records
from hil.config import HilConfig

__all__ = ["ArmsInFlight", "arm_context", "run_arms", "start_arms", "finish_arms"]


def arm_context(run_dir: Path, out: Path, cfg: HilConfig, card, echo=print, seed: int = 0) -> ArmContext:
    """The runners' context with this command line's progress lines."""
    return ArmContext(run_dir, out, cfg, card, echo, seed, progress)


def _arm_worker(run_dir: Path, cfg: HilConfig, card, seed: int, route: str) -> list[dict]:
    """One arm in a worker process (one torch thread: the workers share the cores)."""
    import torch

    torch.set_num_threads(1)
    return run_arm(arm_context(run_dir, run_dir, cfg, card, lambda m: print(m, flush=True), seed), route)


# Submission order for the workers, longest first (the fifteenth session's main job, in workers
# beside the candidate's evaluations, AVX2 host: tuning ~120 s at 4 generations, offline's two
# fits and evaluations ~155, calibration ~85, dataset ~73, residual-zero ~32), so that the last
# one to finish is a short one.
_LONGEST_FIRST = ("tuning", "offline-replay", "offline", "calibration", "dataset", "residual-zero")


@dataclass
class ArmsInFlight:
    """Arms running in worker processes while the block's own evaluations go on (not frozen:
    it owns the pool). `finish_arms` waits for them; `abort` stops them when the block fails."""

    pool: object  # concurrent.futures.ProcessPoolExecutor
    futures: dict  # route -> Future[list[dict]]
    started: float
    torch_threads: int  # this process's, restored when the arms are done

    def abort(self) -> None:
        for process in list(getattr(self.pool, "_processes", {}).values()):
            process.terminate()  # a failed block must not wait minutes for arms nobody will read
        self.pool.shutdown(wait=False, cancel_futures=True)
        _set_torch_threads(self.torch_threads)


def _set_torch_threads(n: int) -> int:
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    return before


def _announce(s, workers: int) -> None:
    plan = s.card.arms
    s.echo(f"arms: {', '.join(plan.run)} on {s.card.failure_slice} ({s.card.eval_episodes} evaluation episodes each"
           + (f", {workers} at a time in worker processes, beside the candidate's evaluations)" if workers > 1 else ")"))


def start_arms(s):
    """The block stage after training: with `block.arm_workers` > 1, every arm the card
    pre-registers starts in worker processes on the block's data, while the main process
    selects, evaluates and stages the RL candidate; `finish_arms` collects them. Arms are
    independent (each writes its own folders), so their records are the same as in series."""
    plan = s.card.arms
    workers = min(s.cfg.block.arm_workers, len(plan.run))
    if workers <= 1:
        return s  # finish_arms runs them in series
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    _announce(s, workers)
    order = sorted(plan.run, key=lambda r: _LONGEST_FIRST.index(r) if r in _LONGEST_FIRST else len(_LONGEST_FIRST))
    from hil.proc import die_with_parent

    pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=die_with_parent,
                               initargs=(os.getpid(),))
    futures = {route: pool.submit(_arm_worker, s.out, s.cfg, s.card, s.cfg.block.seed, route) for route in order}
    # One torch thread here while the workers run: with more busy threads than cores, a
    # second OpenMP thread spins waiting for a descheduled peer (evaluation ran 2-4x slower).
    return replace(s, arms_in_flight=ArmsInFlight(pool, futures, time.monotonic(), _set_torch_threads(1)))


def finish_arms(s):
    """Wait for the arms `start_arms` started (or, with one worker, run them here in series);
    a worker that died leaves a failed record, and the block goes on."""
    plan = s.card.arms
    flight = getattr(s, "arms_in_flight", None)
    if flight is None:
        if plan.run:
            _announce(s, 1)
            ctx = arm_context(s.out, s.out, s.cfg, s.card, s.echo, s.cfg.block.seed)
            for route in plan.run:
                run_arm(ctx, route)
        return s
    try:
        for route, future in flight.futures.items():
            try:
                future.result()
            except Exception as exc:  # noqa: BLE001 - a worker that died: the arm failed, the block goes on
                write_records(s.out, [failed_record(route, route, exc, flight.started)], s.echo)
    finally:
        flight.pool.shutdown(wait=True)
        _set_torch_threads(flight.torch_threads)
    return replace(s, arms_in_flight=None)


def run_arms(s):
    """Every arm the card pre-registers, on the block's data: `start_arms` then `finish_arms`."""
    return finish_arms(start_arms(s))
