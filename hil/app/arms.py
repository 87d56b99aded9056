"""The block's stages for the cheaper arms (`[arms]` in the card): every pre-registered route
runs on the block's data (`hil.budgets.arms.runners`) in worker processes — those whose data
exist before training from its start, beside it (`start_independent_arms`), the RL-dependent
ones after it, beside the candidate's evaluations (`start_arms`) — and `finish_arms` collects
them; each is scored like the RL candidate (`hil.budgets.arms.table`). `hil arm run ROUTE
--run DIR` runs one on its own.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

from hil.app.console import progress
from hil.budgets.arms.routes import ROUTES
from hil.budgets.arms.runners import ArmContext, failed_record, record_line, run_arm, write_records
from hil.budgets.arms.spare import SpareCores
from hil.config import HilConfig
from hil.proc import die_with_parent, host_cores, pool_processes, spawn_pool, stop_pool

__all__ = ["ArmsInFlight", "BESIDE_TRAINING_LOG", "arm_context", "run_arms", "start_independent_arms",
           "start_arms", "finish_arms"]


def arm_context(run_dir: Path, out: Path, cfg: HilConfig, card, echo=print, seed: int = 0) -> ArmContext:
    """The runners' context with this command line's progress lines."""
    return ArmContext(run_dir, out, cfg, card, echo, seed, progress)


_SPARE = None  # in a worker: the block's count of idle cores (a multiprocessing Value), from its initializer


def _arm_worker(run_dir: Path, cfg: HilConfig, card, seed: int, route: str) -> list[dict]:
    """One arm in a worker process (one torch thread: the workers share the cores)."""
    import torch

    torch.set_num_threads(1)
    ctx = replace(arm_context(run_dir, run_dir, cfg, card, lambda m: print(m, flush=True), seed),
                  spare=SpareCores(_SPARE))
    return run_arm(ctx, route)


def _after_training(parent_pid: int, spare) -> None:
    """A worker started after training: it dies with the block and may use its idle cores."""
    global _SPARE
    die_with_parent(parent_pid)
    _SPARE = spare


def _beside_training(parent_pid: int, cpus: list[int], log: Path, spare=None) -> None:
    """A worker started with training: it dies with the block, yields to the actors (nice 10)
    on the cores the learner leaves them, and writes its lines to `log`, not over the
    training's progress line."""
    global _SPARE
    _SPARE = spare
    die_with_parent(parent_pid)
    os.nice(10)
    if cpus:
        os.sched_setaffinity(0, set(cpus))
    log.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    sys.stdout.reconfigure(line_buffering=True)  # every line on disk as it is written: the worker
    sys.stderr.reconfigure(line_buffering=True)  # is terminated, not waited for, once its arms are in


# Submission order for the workers, longest first by CPU time, so that the last one to finish
# is a short one (the twenty-seventh session's blocks beside training, ACT card / main job,
# AVX2 host, CPU seconds: offline's two fits and evaluations 215 / 211, tuning 148 / 110,
# dataset 94 / 57, calibration 73 / 66, residual-zero 28 / 25; with tuning first the ACT
# card's dataset arm started last and ran alone after training).
_LONGEST_FIRST = ("offline-replay", "offline", "tuning", "dataset", "calibration", "residual-zero")
BESIDE_TRAINING_LOG = "arms/beside-training.log"  # in the block's folder


@dataclass
class ArmsInFlight:
    """Arms running in worker processes while the block goes on (not frozen: it owns the
    pools). `finish_arms` waits for them; `abort` stops them when the block fails."""

    pools: list  # concurrent.futures.ProcessPoolExecutor, one per start
    futures: dict  # route -> Future[list[dict]]
    started: float
    torch_threads: int  # this process's, restored when the arms are done
    beside_training: tuple[str, ...] = ()  # the routes started with training (their lines are in a log)
    spare: object = None  # multiprocessing Value("i"): the cores no task uses, shared with the workers

    def offer_idle_cores(self) -> int:
        """The block's own work is done: every core not running an arm is the arms' to use
        (`hil.budgets.arms.spare`), and each arm's core when it ends. Returns the count now."""
        running = [f for f in self.futures.values() if not f.done()]
        if self.spare is None or not running:
            return 0
        spare = SpareCores(self.spare)
        spare.offer(host_cores() - len(running))
        for future in running:
            future.add_done_callback(lambda _f: spare.give())
        return max(0, host_cores() - len(running))

    def abort(self) -> None:
        for pool in self.pools:
            stop_pool(pool)  # a failed block must not wait minutes for arms nobody will read
        _set_torch_threads(self.torch_threads)

    def release(self) -> None:
        """Training is over: the workers started beside it may use every core."""
        for pool in self.pools:
            for process in pool_processes(pool):
                try:
                    os.sched_setaffinity(process.pid, os.sched_getaffinity(0))
                except OSError:  # it just ended
                    pass


def _set_torch_threads(n: int) -> int:
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    return before


def _announce(s, workers: int, routes, when: str = "beside the candidate's evaluations", pooled: bool = False) -> None:
    pool = f", {workers} at a time in worker processes" if workers > 1 else ", in a worker process" if pooled else ""
    s.echo(f"arms: {', '.join(routes)} on {s.card.failure_slice} ({s.card.eval_episodes} evaluation episodes each"
           + (f"{pool}, {when})" if pool else ")"))


def _spare_value():
    import multiprocessing as mp

    return mp.get_context("spawn").Value("i", 0)  # no core is spare until finish_arms says so


def _ordered(routes) -> list[str]:
    return sorted(routes, key=lambda r: _LONGEST_FIRST.index(r) if r in _LONGEST_FIRST else len(_LONGEST_FIRST))


def start_independent_arms(s):
    """The stage before training: with `block.arm_workers` > 1 and `block.arms_beside_training`,
    the arms whose data exist already (demos, the baseline's evaluation, the person's
    corrections of the baseline they collect themselves: every route that is not RL-dependent)
    start in worker processes now and run through training. The learner keeps its own core;
    the workers, niced, share the actors' cores (`hil.proc.cpu_layout`), where the actors
    mostly wait for the learner. Their records are the same as after training."""
    from hil.proc import cpu_layout

    routes = [r for r in s.card.arms.run if not ROUTES[r].rl_dependent]
    workers = min(s.cfg.block.arm_workers, len(routes))
    if s.cfg.block.arm_workers <= 1 or not routes or not s.cfg.block.arms_beside_training:
        return s  # one worker: every arm in series after training
    layout = cpu_layout(s.cfg.learner.torch_threads) if s.cfg.block.pin_learner else None
    _announce(s, workers, routes, f"beside training, niced, lines in {BESIDE_TRAINING_LOG}", pooled=True)
    spare = _spare_value()
    pool = spawn_pool(workers, _beside_training, (os.getpid(), (layout or {}).get("others", []),
                                             s.out / BESIDE_TRAINING_LOG, spare))
    futures = {route: pool.submit(_arm_worker, s.out, s.cfg, s.card, s.cfg.block.seed, route)
               for route in _ordered(routes)}
    return replace(s, arms_in_flight=ArmsInFlight([pool], futures, time.monotonic(), _set_torch_threads(1),
                                                  tuple(routes), spare))


def start_arms(s):
    """The block stage after training: with `block.arm_workers` > 1, every arm the card
    pre-registers and `start_independent_arms` did not start begins in worker processes on
    the block's data, while the main process selects, evaluates and stages the RL candidate;
    `finish_arms` collects them. Arms are independent (each writes its own folders), so their
    records are the same as in series."""
    plan = s.card.arms
    flight = s.arms_in_flight
    if flight is not None:
        flight.release()
    routes = [r for r in plan.run if flight is None or r not in flight.futures]
    workers = min(s.cfg.block.arm_workers, len(routes))
    if flight is None and workers <= 1:
        return s  # finish_arms runs them in series
    if not routes:
        return s
    _announce(s, workers, routes, pooled=True)
    spare = flight.spare if flight is not None else _spare_value()
    pool = spawn_pool(workers, _after_training, (os.getpid(), spare))
    futures = {route: pool.submit(_arm_worker, s.out, s.cfg, s.card, s.cfg.block.seed, route)
               for route in _ordered(routes)}
    if flight is None:
        # One torch thread here while the workers run: with more busy threads than cores, a
        # second OpenMP thread spins waiting for a descheduled peer (evaluation ran 2-4x slower).
        return replace(s, arms_in_flight=ArmsInFlight([pool], futures, time.monotonic(), _set_torch_threads(1),
                                                      spare=spare))
    flight.pools.append(pool)
    flight.futures.update(futures)
    return s


def finish_arms(s):
    """Wait for the arms `start_independent_arms` and `start_arms` started (or, with one
    worker, run them here in series); a worker that died leaves a failed record, and the
    block goes on."""
    plan = s.card.arms
    if s.eval_worker is not None:  # the block's evaluations are done: its core goes to the arms
        s.eval_worker.close()
        s = replace(s, eval_worker=None)
    flight = getattr(s, "arms_in_flight", None)
    if flight is None:
        if plan.run:
            _announce(s, 1, plan.run)
            ctx = arm_context(s.out, s.out, s.cfg, s.card, s.echo, s.cfg.block.seed)
            for route in plan.run:
                run_arm(ctx, route)
        return s
    idle = flight.offer_idle_cores()
    if idle:
        s.echo(f"arms: {idle} idle core(s) offered to the evaluations of the arms still running")
    try:
        for route, future in flight.futures.items():
            try:
                records = future.result()
            except Exception as exc:  # noqa: BLE001 - a worker that died: the arm failed, the block goes on
                write_records(s.out, [failed_record(route, route, exc, flight.started)], s.echo)
                continue
            if route in flight.beside_training:  # its own lines went to the log
                for rec in records:
                    s.echo(record_line(rec, " (beside training)"))
    finally:
        # Every arm's records are in (or the block is stopping): the workers are stopped, not
        # waited for. An idle worker took ~3 s to exit by itself, and finish_arms waited 10 s.
        for pool in flight.pools:
            stop_pool(pool)
        _set_torch_threads(flight.torch_threads)
    return replace(s, arms_in_flight=None)


def run_arms(s):
    """Every arm the card pre-registers, on the block's data: `start_arms` then `finish_arms`."""
    return finish_arms(start_arms(s))
