"""Evaluations after training on two cores: one worker process beside the block's own.

After training the learner's core is free, and the block's evaluations (checkpoint
selection, the candidate's 200 episodes, Stage B's paired batches) are independent
episodes on fixed seeds. `EvalWorker` runs one share of each in a spawned process while
the main process runs the other; an episode's record depends only on its seed (the loop is
deterministic), so the records are the same files as in series.

    worker = EvalWorker.start(cfg)       # None when block.eval_workers is 1 or one core
    row = evaluate_split(worker, cfg, policy, slice_name, n, seed0, out_dir)
    a, b = both(worker, (fn, args, kwargs), (fn, args, kwargs))
    worker.close()
"""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from hil.config import HilConfig
from hil.proc import host_cores, one_thread_worker, spawn_pool, stop_pool
from hil.stats import SuccessRow, merge_rows

__all__ = ["EvalWorker", "evaluate_split", "both", "merge_rows"]

Call = tuple[Callable, tuple, dict]  # a picklable function, its arguments and keywords


@dataclass
class EvalWorker:
    """One spawned process for the block's evaluations (not frozen: it owns the pool)."""

    pool: ProcessPoolExecutor

    @classmethod
    def start(cls, cfg: HilConfig) -> EvalWorker | None:
        if min(cfg.block.eval_workers, host_cores()) <= 1:
            return None
        pool = spawn_pool(1, one_thread_worker, (os.getpid(),))
        pool.submit(int).result()  # started now (imports, ~3 s), not at the first evaluation
        return cls(pool)

    def submit(self, call: Call):
        fn, args, kwargs = call
        return self.pool.submit(fn, *args, **kwargs)

    def close(self) -> None:
        stop_pool(self.pool)  # nothing of its is owed once the block stops asking


def both(worker: EvalWorker | None, first: Call, second: Call) -> tuple:
    """`first` in the worker while `second` runs here (both here, in order, without a worker)."""
    if worker is None:
        return first[0](*first[1], **first[2]), second[0](*second[1], **second[2])
    future = worker.submit(first)
    here = second[0](*second[1], **second[2])
    return future.result(), here


def evaluate_split(worker: EvalWorker | None, cfg: HilConfig, policy: str, slice_name: str, episodes: int,
                   seed0: int, out_dir: Path | None = None, run_cfg: HilConfig | None = None,
                   episode0: int = 0) -> SuccessRow:
    """`hil.actors.evaluate.evaluate` with the first half of the episodes in the worker: the
    same episode numbers, seeds and files, the same row."""
    from hil.actors.evaluate import evaluate

    half = episodes // 2
    if worker is None or half == 0:
        return evaluate(cfg, policy, slice_name, episodes, seed0, out_dir, run_cfg=run_cfg, episode0=episode0)
    first = (evaluate, (cfg, policy, slice_name, half, seed0, out_dir),
             {"run_cfg": run_cfg, "episode0": episode0})
    second = (evaluate, (cfg, policy, slice_name, episodes - half, seed0 + half, out_dir),
              {"run_cfg": run_cfg, "episode0": episode0 + half})
    return merge_rows(*both(worker, first, second))
