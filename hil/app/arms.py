"""The block's stages for the cheaper arms (`[arms]` in the card): every pre-registered route
runs (`hil.budgets.arms.runners`) in worker processes — those that need no training data
from before training, on the actors' cores (`start_early_arms`), the rest after it, beside
the candidate's evaluations (`start_arms`, `finish_arms`) — and is scored
like the RL candidate (`hil.budgets.arms.table`). `hil arm run ROUTE --run DIR` runs one on
its own.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

from hil.app.console import progress
from hil.budgets.arms.runners import ArmContext, failed_record, run_arm, write_records
from hil.config import HilConfig

__all__ = ["ArmsInFlight", "arm_context", "run_arms", "start_early_arms", "start_arms", "finish_arms"]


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
    """Arms running in worker processes while the block's own work goes on (not frozen: it
    owns the pools). `finish_arms` waits for them; `abort` stops them when the block fails."""

    pools: list  # concurrent.futures.ProcessPoolExecutor, one per start
    futures: dict  # route -> Future[list[dict]]
    started: float
    torch_threads: int  # this process's, restored when the arms are done

    def abort(self) -> None:
        for pool in self.pools:
            for process in list(getattr(pool, "_processes", {}).values()):
                process.terminate()  # a failed block must not wait minutes for arms nobody will read
            pool.shutdown(wait=False, cancel_futures=True)
        _set_torch_threads(self.torch_threads)


def _pinned_worker(cpus: list[int]) -> None:
    """A worker beside training: on the actors' cores, and behind them (nice 10), so that the
    actor, its operator and the router act first and the learner's core stays its own."""
    import os

    from hil.proc import pin_threads

    pin_threads(cpus)
    os.nice(10)


def _data_free(plan) -> list[str]:
    from hil.budgets.arms.routes import ROUTES

    return [r for r in plan.run if r in ROUTES and not ROUTES[r].sources]


def start_early_arms(s):
    """Before training: the arms that use none of the block's data (residual-zero, calibration,
    tuning) start in one worker on the cores the learner leaves to the actors, where the actor
    mostly waits for the learner; `start_arms` adds the rest after training. Without a core
    to spare (`hil.proc.cpu_layout`) or with one arm worker, they all wait for `start_arms`."""
    from hil.proc import cpu_layout

    plan = s.card.arms if s.card is not None else None
    layout = cpu_layout(s.cfg.learner.torch_threads) if s.cfg.block.pin_learner else None
    early = _data_free(plan) if plan is not None else []
    if not early or layout is None or s.cfg.block.arm_workers <= 1:
        return s
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    s.echo(f"arms that need no training data ({', '.join(early)}) start now, beside training, on CPU "
           f"{','.join(map(str, layout['others']))} behind the actor")
    pool = ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"), initializer=_pinned_worker,
                               initargs=(layout["others"],))
    futures = {route: pool.submit(_arm_worker, s.out, s.cfg, s.card, s.cfg.block.seed, route)
               for route in _by_length(early)}
    return replace(s, arms_in_flight=ArmsInFlight([pool], futures, time.monotonic(), _set_torch_threads(1)))


def _by_length(routes) -> list[str]:
    return sorted(routes, key=lambda r: _LONGEST_FIRST.index(r) if r in _LONGEST_FIRST else len(_LONGEST_FIRST))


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
    early = s.arms_in_flight
    todo = [r for r in plan.run if early is None or r not in early.futures]
    workers = min(s.cfg.block.arm_workers, len(todo))
    if workers <= 1 and early is None:
        return s  # finish_arms runs them in series
    if not todo:
        return s
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    _announce(s, max(workers, 2))
    pool = ProcessPoolExecutor(max(1, workers), mp_context=mp.get_context("spawn"))
    futures = {route: pool.submit(_arm_worker, s.out, s.cfg, s.card, s.cfg.block.seed, route)
               for route in _by_length(todo)}
    if early is not None:
        return replace(s, arms_in_flight=replace(early, pools=[*early.pools, pool],
                                                 futures={**early.futures, **futures}))
    # One torch thread here while the workers run: with more busy threads than cores, a
    # second OpenMP thread spins waiting for a descheduled peer (evaluation ran 2-4x slower).
    return replace(s, arms_in_flight=ArmsInFlight([pool], futures, time.monotonic(), _set_torch_threads(1)))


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
        for pool in flight.pools:
            pool.shutdown(wait=True)
        _set_torch_threads(flight.torch_threads)
    return replace(s, arms_in_flight=None)


def run_arms(s):
    """Every arm the card pre-registers, on the block's data: `start_arms` then `finish_arms`."""
    return finish_arms(start_arms(s))
