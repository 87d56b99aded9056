"""What every block process does before its loop: parse its arguments, load the config,
catch signals, settle the GC — `process_main`, shared by the actor, learner, keeper and
operator processes. `settle_gc` matters for latency: CPython's full (generation 2) collection
walks every tracked object, and after `import torch` that is several hundred thousand
of them — a pause of ~150 ms that stalled every in-flight transition at once
(measured with `bench/transport.py`). Freezing what start-up allocated takes those
objects out of every later collection; what the loop allocates is still collected.
"""

from __future__ import annotations

import argparse
import ctypes
import errno
import gc
import json
import logging
import os
import signal
import sys
import time
from pathlib import Path
from typing import Callable

from hil.config import ConfigError, HilConfig, load_config
from hil.env_spaces import ENV_FAILED, EnvProblem

__all__ = ["add_config_arguments", "settle_gc", "stop_on_signals", "load_config_or_none", "StopFlag", "process_main",
           "host_cores", "thread_problems", "cpu_layout", "pin_threads", "CPUS_ENV", "LAUNCHER_ENV",
           "die_with_parent", "UNRECOVERABLE", "MISSING_DEPENDENCY", "FAULT_NAMES", "PIDS_FILE", "start_ticks",
           "alive_from_earlier_run", "cpu_seconds", "ProcessCpu", "spawn_pool", "pool_processes", "stop_pool", "one_thread_worker",
           "START_GATE_ENV", "wait_for_start_gate"]

CPUS_ENV = "HIL_CPUS"  # "0,2": the cores a block process runs on (set by the launcher)
LAUNCHER_ENV = "HIL_LAUNCHER_PID"  # the launcher that started this block process
# A file the launcher creates once the learner, keeper and operators beat: a local actor is
# started beside them (its imports and its cell's build overlap theirs) and waits for this file
# before its first step, so that no transition or state goes unanswered.
START_GATE_ENV = "HIL_START_GATE"
PIDS_FILE = "pids.json"  # DIR/pids.json: the launcher and every process it started, with their start times
# Exit codes of faults a restart cannot fix (the launcher stops the block instead of
# restarting into them): a full disk or quota, a read-only or forbidden folder, a missing module.
UNRECOVERABLE = {errno.ENOSPC: 74, errno.EDQUOT: 74, errno.EROFS: 73, errno.EACCES: 77, errno.EPERM: 77}
MISSING_DEPENDENCY = 69
FAULT_NAMES = {74: "disk full", 73: "read-only file system", 77: "permission denied", 69: "missing dependency",
               ENV_FAILED: "env failed"}
_PR_SET_PDEATHSIG = 1


def die_with_parent(parent_pid: int, sig: int = signal.SIGTERM) -> None:
    """Have the kernel send `sig` to this process when its parent dies (Linux PR_SET_PDEATHSIG;
    a no-op elsewhere), and leave at once if `parent_pid` is already gone (it died before the
    call). A launcher killed with SIGKILL then leaves no process of its block behind."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
    except (OSError, AttributeError):
        return
    if os.getppid() != parent_pid:
        os._exit(1)


def spawn_pool(workers: int, initializer: Callable, initargs: tuple):
    """A ProcessPoolExecutor of `workers` spawned processes (a fresh interpreter each: no
    forked torch or zenoh state), each set up by `initializer(*initargs)`."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=initializer,
                               initargs=initargs)


def one_thread_worker(parent_pid: int) -> None:
    """A `spawn_pool` initializer for evaluation workers: it dies with `parent_pid` and runs one
    torch thread (evaluation runs one small network per step: more threads only spin)."""
    import torch

    die_with_parent(parent_pid)
    torch.set_num_threads(1)


def pool_processes(pool) -> list:
    """The live worker processes of a ProcessPoolExecutor (none once it is shut down)."""
    return list((getattr(pool, "_processes", None) or {}).values())


def stop_pool(pool) -> None:
    """Stop a pool now: its workers terminated, its queued calls cancelled, nothing waited for
    but its manager thread (it ends as soon as it sees the workers gone, at most 2 s)."""
    manager = getattr(pool, "_executor_manager_thread", None)
    for process in pool_processes(pool):
        process.terminate()
    pool.shutdown(wait=False, cancel_futures=True)
    if manager is not None:
        manager.join(timeout=2.0)
        # CPython 3.11's exit hook wakes every manager thread it still knows through its pipe, one
        # the thread has already closed included: "OSError: Bad file descriptor" at the launcher's exit
        # (seen after a full disk stopped a block). A stopped pool's thread needs no waking.
        from concurrent.futures import process as futures_process

        futures_process._threads_wakeups.pop(manager, None)


def host_cores() -> int:
    """The cores this process may run on (its CPU affinity, else the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def cpu_layout(learner_threads: int, cores: list[int] | None = None) -> dict[str, list[int]] | None:
    """The learner on cores of its own (the last `learner_threads`), the block's other processes
    (actors, operators, keeper, the launcher's router) on the rest; None when no core is left
    over. On 2 cores, 1 + 1 ran the learner 1.5–1.8× as fast as 2 threads shared by everything
    (126 → 189–223 critic updates/s in a 6 000-step block): its OpenMP threads are no longer
    preempted by the actor, operator, keeper and router."""
    cores = sorted(os.sched_getaffinity(0)) if cores is None else sorted(cores)
    if learner_threads < 1 or len(cores) <= learner_threads:
        return None
    return {"learner": cores[-learner_threads:], "others": cores[:-learner_threads]}


def pin_threads(cpus: set[int] | list[int]) -> set[int]:
    """Move every thread of this process onto `cpus` (threads started later inherit it from
    theirs); returns the calling thread's previous set."""
    before = os.sched_getaffinity(0)
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setaffinity(int(tid), set(cpus))
        except (OSError, ValueError):  # a thread that just ended
            pass
    return before


def thread_problems(cfg: HilConfig, cores: int | None = None) -> str:
    """'' or one line: torch threads beyond the host's cores only queue behind each other (and
    behind the actor): a learner given 4 threads on 2 cores ran slower than on 1."""
    cores = host_cores() if cores is None else cores
    bad = [f"{name}.torch_threads = {n}" for name, n in (("learner", cfg.learner.torch_threads),
                                                         ("actor", cfg.actor.torch_threads)) if n > cores]
    return f"{' and '.join(bad)} is more than this host's {cores} cores" if bad else ""


def add_config_arguments(p: argparse.ArgumentParser) -> None:
    """`--config FILE` and repeatable `--set KEY=VALUE`, as every block process takes them."""
    p.add_argument("--config", type=Path, default=None,
                   help="TOML config file (default: built-in defaults; block processes read the frozen config.toml)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config value, e.g. --set learner.utd=4 (repeatable)")


def settle_gc() -> None:
    """Collect once, then move every surviving object into the permanent generation."""
    gc.collect()
    gc.freeze()


class StopFlag:
    """Set by SIGTERM/SIGINT; call it to read. `on_stop`, when set, runs in the handler too
    (an actor sets it to finish the current step and close its record)."""

    def __init__(self) -> None:
        self.stopped = False
        self.on_stop: Callable[[], None] | None = None

    def __call__(self) -> bool:
        return self.stopped

    def set(self, signum=None, frame=None) -> None:
        self.stopped = True
        if self.on_stop is not None:
            self.on_stop()


def stop_on_signals(on_stop: Callable[[], None] | None = None) -> StopFlag:
    """Install SIGTERM/SIGINT handlers that set a flag (and call `on_stop`); returns the flag."""
    flag = StopFlag()
    flag.on_stop = on_stop
    signal.signal(signal.SIGTERM, flag.set)
    signal.signal(signal.SIGINT, flag.set)
    return flag


def process_main(prog: str, description: str, add_arguments: Callable[[argparse.ArgumentParser], None],
                 run: Callable[[HilConfig, argparse.Namespace, StopFlag], int], argv: list[str] | None,
                 log_name: Callable[[argparse.Namespace], str], epilog: str | None = None,
                 usage_errors: tuple[type[Exception], ...] = ()) -> int:
    """The entry of a block process: arguments (`--config`, `--set` and its own), logging,
    the config (exit 2 with the reason on a bad one), signals, GC; then `run(cfg, args, stop)`.
    An exception of `usage_errors` is printed as `prog: <why>` and exits 2."""
    p = argparse.ArgumentParser(prog=prog, description=description, epilog=epilog,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_arguments(p)
    add_arguments(p)
    args = p.parse_args(argv)
    if os.environ.get(LAUNCHER_ENV):
        die_with_parent(int(os.environ[LAUNCHER_ENV]))
    if os.environ.get(CPUS_ENV):  # the launcher's layout (`cpu_layout`), before any thread starts
        pin_threads({int(c) for c in os.environ[CPUS_ENV].split(",")})
    logging.basicConfig(level=logging.INFO, format=f"[{log_name(args)}] %(message)s")
    cfg = load_config_or_none(prog, args.config, args.overrides)
    if cfg is None:
        return 2
    too_many = thread_problems(cfg)
    if too_many:
        print(f"{prog}: {too_many}", file=sys.stderr)
        return 2
    stop = stop_on_signals()
    settle_gc()
    try:
        return run(cfg, args, stop)
    except usage_errors as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        code = UNRECOVERABLE.get(exc.errno or 0)
        if code is None:
            raise
        _say(f"{prog}: {exc.strerror}: {exc.filename or '?'}")  # the disk may take no more: maybe lost
        return code
    except ImportError as exc:
        _say(f"{prog}: a dependency is missing: {exc}")
        return MISSING_DEPENDENCY
    except EnvProblem as exc:  # the user's env: the launcher stops the block with this line
        _say(f"{prog}: {exc}")
        return ENV_FAILED


def _say(line: str) -> None:
    try:
        print(line, file=sys.stderr, flush=True)
    except OSError:
        pass


def load_config_or_none(prog: str, path: Path | None, overrides: list[str]) -> HilConfig | None:
    """The config, or None after printing `prog: <why>` to stderr (the caller exits 2)."""
    try:
        return load_config(path, overrides)
    except ConfigError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return None


def _stat_fields(pid: int) -> list[str] | None:
    """/proc/<pid>/stat from field 3 (the state) on: the command name before it may hold spaces
    and parentheses, so it is cut at the last ")"; None when the process is gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    except OSError:
        return None


def start_ticks(pid: int) -> int:
    """The process's start time (clock ticks since boot, /proc/<pid>/stat field 22): with the
    pid, it names one process even after the pid is reused; -1 when it is gone."""
    fields = _stat_fields(pid)
    if fields is None:
        return -1
    return -1 if fields[0] in ("Z", "X") else int(fields[19])  # a zombie has ended (nobody reaped it yet)


def cpu_seconds(pid: int) -> float | None:
    """CPU time the process has used so far, user + system over all its threads (s,
    /proc/<pid>/stat fields 14 and 15); None when it is gone."""
    fields = _stat_fields(pid)
    return None if fields is None else (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class ProcessCpu:
    """CPU seconds per named process across its restarts (and a resumed block's earlier runs):
    the incarnations that ended, plus the running one's last sample; the caller's own as "launcher"."""

    def __init__(self, prior: dict[str, float] | None = None) -> None:
        self.ended = {n: float(v) for n, v in (prior or {}).items()}  # the launcher's earlier runs too
        self.running: dict[str, float] = {}
        self.own0 = self.ended.pop("launcher", 0.0)

    def restarted(self, name: str) -> None:
        """`name` is about to start again: what its ended incarnation used stays counted."""
        self.ended[name] = self.ended.get(name, 0.0) + self.running.pop(name, 0.0)

    def sample(self, pids: dict[str, int]) -> dict[str, float]:
        """Sample the running processes ({name: pid}); a process gone keeps its last sample."""
        for name, pid in pids.items():
            used = cpu_seconds(pid)
            if used is not None:
                self.running[name] = used
        names = dict.fromkeys([*self.ended, *self.running])
        return {**{n: round(self.ended.get(n, 0.0) + self.running.get(n, 0.0), 2) for n in names},
                "launcher": round(self.own0 + time.process_time(), 2)}


def alive_from_earlier_run(out: Path) -> list[str]:
    """'name (pid N)' for each process of the block's last run that is still alive."""
    try:
        pids = json.loads((Path(out) / PIDS_FILE).read_text())
    except (OSError, ValueError):
        return []
    alive = []
    for name, entry in pids.items():
        pid, started = int(entry["pid"]), int(entry["started"])
        if pid != os.getpid() and started >= 0 and start_ticks(pid) == started:
            alive.append(f"{name} (pid {pid})")
    return alive


def wait_for_start_gate(timeout_s: float, should_stop: Callable[[], bool] = lambda: False) -> float:
    """Block until the launcher's start gate (`START_GATE_ENV`) exists; returns the seconds waited
    (0 without a gate: a process not started by a launcher). Raises TimeoutError after `timeout_s`."""
    gate = os.environ.get(START_GATE_ENV)
    if not gate:
        return 0.0
    t0 = time.monotonic()
    while not os.path.exists(gate):
        if should_stop():
            break
        if time.monotonic() - t0 > timeout_s:
            raise TimeoutError(f"the launcher's start gate {gate} did not open within {timeout_s:.0f} s")
        time.sleep(0.02)
    return time.monotonic() - t0
