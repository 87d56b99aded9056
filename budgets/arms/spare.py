"""An arm's evaluation on a core the block has left idle.

After training the block waits in `finish_arms` for the arms still running, and a core
that neither they nor the block's own evaluations use is idle. On a two-core host the last
long arm used to run alone for minutes (the ACT card's dataset arm: ~150 s, the other worker
having nothing left). `SpareCores` is a count the block keeps in shared memory: the cores no
task is using. `finish_arms` sets it and raises it as each arm ends; an arm's evaluation,
which runs its episodes in slices, asks for a core before each slice and, with one, hands the
later half of what is left to a helper process there.

An episode's record depends only on its seed (and on no action missing Π_C's wall-clock
deadline), so the files and the row are the ones one process would have written (tested);
the person's watched episodes go to the helper as one piece, with the person's seed, so
their records do not depend on the split either. The helper's CPU time is charged to the
arm (`HelperUse`).
"""

from __future__ import annotations

import os
import time
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

from hil.config import HilConfig
from hil.stats import SuccessRow, merge_rows

__all__ = ["SpareCores", "HelperUse", "SharedEvaluation", "evaluate_sharing", "SLICE_EPISODES", "MIN_HANDED"]

SLICE_EPISODES = 20  # episodes between two asks for a spare core (a slice rebuilds the env: ~5 ms)
MIN_HANDED = 20  # a helper costs ~3 s of start-up (spawn, imports): fewer episodes are not worth it


class SpareCores:
    """Cores no task of the block is using, counted in a `multiprocessing.Value("i")` that the
    block and its worker processes share (None: never any; an ad-hoc `hil arm run`)."""

    def __init__(self, value=None) -> None:
        self.value = value

    def claim(self) -> bool:
        if self.value is None:
            return False
        with self.value.get_lock():
            if self.value.value <= 0:
                return False
            self.value.value -= 1
            return True

    def give(self, n: int = 1) -> None:
        if self.value is not None:
            with self.value.get_lock():
                self.value.value += n

    def offer(self, n: int) -> None:
        """Set the count (the block, when its own evaluations are done)."""
        if self.value is not None:
            with self.value.get_lock():
                self.value.value = max(0, n)


@dataclass(frozen=True)
class HelperUse:
    """What one evaluation handed to a helper on a spare core."""

    name: str  # the evaluation's (an arm's record of the same name is charged its CPU)
    episodes: int  # unassisted episodes the helper ran (the last ones)
    watched: bool  # whether the person's watched episodes ran there too
    cpu_s: float  # the helper's CPU time
    wall_s: float  # from the hand-over to the helper's last result


@dataclass(frozen=True)
class SharedEvaluation:
    row: SuccessRow  # the unassisted episodes', as one process would have returned it
    watched: object  # the watched call's result (None without one)
    watched_s: float  # its wall-clock, wherever it ran
    helper: HelperUse | None


def _run_units(units: list[tuple]) -> tuple[list, list[float], float]:
    """In the helper: each (fn, args, kwargs) in order; their results and wall seconds, and the CPU seconds."""
    cpu0, out, walls = time.process_time(), [], []
    for fn, args, kwargs in units:
        t0 = time.monotonic()
        out.append(fn(*args, **kwargs))
        walls.append(time.monotonic() - t0)
    return out, walls, time.process_time() - cpu0


def evaluate_sharing(spare: SpareCores, name: str, cfg: HilConfig, policy: str, slice_name: str, episodes: int,
                     seed0: int, out_dir: Path, progress=None, run_cfg: HilConfig | None = None, watched=None,
                     watched_episodes: int = 0, echo=None, slice_episodes: int | None = None,
                     min_handed: int | None = None) -> SharedEvaluation:
    """`hil.actors.evaluate.evaluate` of `episodes` from seed0 into out_dir, then `watched`
    (a picklable (fn, args, kwargs) running `watched_episodes`, or None), with about half of
    what is left of both on a spare core once one is free before a slice; `echo` says so."""
    from hil.actors.evaluate import evaluate
    from hil.proc import one_thread_worker, spawn_pool, stop_pool

    slice_episodes = slice_episodes or SLICE_EPISODES
    min_handed = min_handed or MIN_HANDED
    if spare.value is None:  # never a spare core: one slice, as a plain evaluation
        slice_episodes = max(1, episodes)
    rows, done, end = [], 0, episodes
    pool = future = None
    handed, handed_watched, t_hand = 0, False, 0.0
    successes = 0

    def shifted(i, n, k):  # this process's progress as a share of the whole evaluation
        if progress:
            progress(done + i, episodes, successes + k)

    try:
        while done < end:
            left = end - done
            if future is None and left >= 2 * min_handed and spare.claim():
                along = watched is not None and (left - watched_episodes) // 2 >= min_handed
                handed = (left - watched_episodes) // 2 if along else left // 2
                first = end - handed
                units = [(evaluate, (cfg, policy, slice_name, handed, seed0 + first, out_dir),
                          {"run_cfg": run_cfg, "episode0": first})]
                if along:  # the person's episodes go too, as one piece: the later part of the work
                    units.append(watched)
                    handed_watched, watched = True, None
                pool = spawn_pool(1, one_thread_worker, (os.getpid(),))
                future, end, t_hand = pool.submit(_run_units, units), first, time.monotonic()
                if echo:
                    echo(f"{name}: episodes {first + 1}–{episodes}" + (" and the watched ones" if along else "")
                         + " handed to a spare core")
                continue
            n = min(slice_episodes, left)
            rows.append(evaluate(cfg, policy, slice_name, n, seed0 + done, out_dir, shifted, run_cfg=run_cfg,
                                 episode0=done))
            done += n
            successes += rows[-1].successes
        watched_result, watched_s = None, 0.0
        if watched is not None:
            t0 = time.monotonic()
            watched_result, watched_s = watched[0](*watched[1], **watched[2]), time.monotonic() - t0
        use = None
        if future is not None:
            try:
                results, walls, cpu_s = future.result()
                use = HelperUse(name, handed, handed_watched, cpu_s, time.monotonic() - t_hand)
            except BrokenProcessPool:  # the helper died (killed, out of memory): its share runs here
                results, walls, _ = _run_units(units)
            rows.append(results[0])
            if handed_watched:
                watched_result, watched_s = results[1], walls[1]
            if progress:
                progress(episodes, episodes, successes + results[0].successes)
    finally:
        if pool is not None:
            stop_pool(pool)
            spare.give()
    if not rows:
        rows.append(evaluate(cfg, policy, slice_name, 0, seed0, out_dir, run_cfg=run_cfg))
    row = rows[0]
    for other in rows[1:]:
        row = merge_rows(row, other)
    return SharedEvaluation(row, watched_result, watched_s, use)
