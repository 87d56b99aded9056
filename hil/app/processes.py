"""The block's processes: start the learner, keeper, operators and actors on one zenoh
session config, watch them, restart the ones that die, stop them.

Each process is `python -m <module>` in a session of its own, with its log in
DIR/logs/. The launcher is a peer on the same loopback mesh: it hears every heartbeat
and the keeper's halt. SIGINT and SIGTERM stop the block like a dead process would:
every child is stopped and its records are closed.

A process that dies mid-block is started again in place with the same arguments after
`block.restart_backoff_s` (doubling for each restart of that process), at most
`block.restarts` times over the block; each restart is a line in DIR/restarts.jsonl (the
summary and the report count them). The restarted process carries on from its own files:
the learner from its last state, an actor after its last complete episode, the keeper
from its meters' snapshot.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

from hil.codec import Rejections
from hil.config import HilConfig
from hil.freshness import new_run_id
from hil.inbox import HaltListener, Inbox
from hil.keys import Keys
from hil.messages import Halt, Heartbeat
from hil.seeds import seed_range
from hil.app.progress import TrainingProgress
from hil.app.remote_roster import RemoteRoster
from hil.proc import (CPUS_ENV, FAULT_NAMES, LAUNCHER_ENV, PIDS_FILE, START_GATE_ENV, UNRECOVERABLE, cpu_layout,
                      ProcessCpu, pin_threads, start_ticks)
from hil.transport import bus_refusals, free_ports, loopback_endpoints, open_transport

__all__ = ["BlockError", "BlockProcesses"]

_REFUSED_LIMIT = 20  # batches refused for their reward version, with none accepted: the block cannot learn


class BlockError(RuntimeError):
    """A block that could not complete: a process died, timed out, or was interrupted."""


@dataclass
class _Proc:
    name: str
    popen: subprocess.Popen
    log: Path

    def tail(self, n: int = 15) -> str:
        try:
            return "\n".join(self.log.read_text().splitlines()[-n:])
        except OSError:
            return ""


class BlockProcesses:
    """`start()`, then `watch()` until every actor is done, then `finish()`; `stop()` on error.
    Use as a context manager: signals are caught inside it and the launcher's link closed after."""

    def __init__(self, cfg: HilConfig, out: Path, frozen_config: Path, echo: Callable[[str], None] = print,
                 after_training_s: float = 0.0) -> None:
        self.cfg, self.out, self.frozen, self.echo = cfg, Path(out), Path(frozen_config), echo
        self.actors = [f"a{i}" for i in range(cfg.block.actors)]
        self.roster = RemoteRoster(cfg, self.out, echo)  # remote actors: they join from other hosts
        self.remote = self.roster.names
        self.operators = [] if cfg.operator.mode == "none" else [f"op-{a}" for a in self.actors + self.remote]
        names = ["learner", "launcher", "keeper", *self.actors, *self.operators]
        # A signed block is a star around the launcher's zenoh router (hil.zenoh_auth); an
        # unsigned one (no keyring) is a full peer mesh on loopback.
        self.star = bool(cfg.transport.keyring)
        self.endpoints = dict(zip(names, loopback_endpoints(free_ports(len(names)))))
        if self.star:
            self.endpoints = {"router": self.endpoints["launcher"]}
        elif self.remote:
            raise BlockError("remote actors join through the block's authenticating router: the block needs its "
                             "keyring (hil block run sets one)")
        (self.out / "endpoints.json").write_text(json.dumps(self.endpoints, indent=1))  # who listens where
        self.keys = Keys(cfg.transport.block)
        # A fresh run id at every start and resume: nothing signed in an earlier run is taken
        # in this one (hil.freshness).
        self.run_id = new_run_id() if self.star else ""
        self.procs: dict[str, _Proc] = {}
        self.args: dict[str, list[str]] = {}  # how each process was started (a restart repeats it)
        self.restart_at: dict[str, float] = {}  # dead processes waiting out their backoff
        self.restarts: dict[str, int] = {}
        self.beats: dict[str, dict] = {}
        self.gate = self.out / "logs" / "start-gate"  # see `start`
        # Start-up, s since the launcher began: each process's spawn, first heartbeat and first
        # work (an actor's first step, the learner's first update); launcher-status.json has it.
        self.startup: dict[str, dict[str, float]] = {}
        self.interrupted = False
        self.halt_reason = "complete: env-step quota reached"
        self.t0 = time.monotonic()
        layout = cpu_layout(cfg.learner.torch_threads) if cfg.block.pin_learner else None
        self.layout = layout or {}  # role → cores ({} = no pinning)
        self._own_cpus: set[int] | None = None
        self.progress = TrainingProgress(cfg.block.total_env_steps, cfg.learner.utd, after_training_s, t0=self.t0)
        try:  # a resumed block: its stopped part's wall-clock and CPU count too
            prior = json.loads((self.out / "launcher-status.json").read_text())
            self.prior_wall_s, prior_cpu = float(prior.get("wall_s", 0.0)), dict(prior.get("cpu_s", {}))
        except (OSError, ValueError, AttributeError, TypeError):
            self.prior_wall_s, prior_cpu = 0.0, {}
        self.cpu = ProcessCpu(prior_cpu)  # CPU s per process, sampled with the status

    def __enter__(self) -> "BlockProcesses":
        ep = self.endpoints
        if self.star:
            extra = (self.cfg.block.router_listen,) if self.remote else ()
            link_cfg = replace(self.cfg.transport, mode="router", listen=(ep["router"], *extra), connect=(),
                               run=self.run_id)
        else:
            link_cfg = replace(self.cfg.transport, listen=(ep["launcher"],),
                               connect=tuple(v for k, v in ep.items() if k != "launcher"))
        self.link = open_transport(link_cfg, principal="launcher")
        if self.layout:  # the router's threads too: they carry every message of the block
            self._own_cpus = pin_threads(self.layout["others"])
        rejections = Rejections("launcher")
        self.health = Inbox(Heartbeat.from_bytes, rejections).subscribe(self.link, self.keys.all_health)
        self.halts = HaltListener(self.link, self.keys, rejections)
        # SIGTERM (kill, timeout, a scheduler) stops the block like Ctrl-C: the processes run in
        # their own sessions, so a launcher that just died would leave them running.
        self._old = {sig: signal.signal(sig, lambda s, f: setattr(self, "interrupted", True))
                     for sig in (signal.SIGINT, signal.SIGTERM)}
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.stop()
        for sig, handler in self._old.items():
            signal.signal(sig, handler)
        self.link.close()
        if self._own_cpus is not None:  # the stages after training use every core
            pin_threads(self._own_cpus)

    # -- start ----------------------------------------------------------------------------------
    def _transport_args(self, name: str) -> list[str]:
        ep = self.endpoints
        if self.star:
            return ["--set", 'transport.mode="client"', "--set", "transport.listen=[]",
                    "--set", f"transport.connect={json.dumps([ep['router']])}",
                    "--set", f"transport.run={json.dumps(self.run_id)}"]
        others = [v for k, v in ep.items() if k != name]
        return ["--set", f"transport.listen={json.dumps([ep[name]])}", "--set", f"transport.connect={json.dumps(others)}"]

    def _spawn(self, name: str, args: list[str]) -> None:
        env = {**os.environ, "PYTHONSAFEPATH": "1", "PYTHONUNBUFFERED": "1", LAUNCHER_ENV: str(os.getpid()),
               START_GATE_ENV: str(self.gate)}
        if self.layout:
            env[CPUS_ENV] = ",".join(str(c) for c in self.layout["learner" if name == "learner" else "others"])
        log = self.out / "logs" / f"{name}.log"
        log.parent.mkdir(parents=True, exist_ok=True)
        self.args[name] = args
        if name in self.procs:  # a restart: the ended incarnation's CPU stays counted
            self.cpu.restarted(name)
        with open(log, "a") as f:  # a restarted process (or a resumed block) adds to its log
            popen = subprocess.Popen([sys.executable, "-m", *args, "--config", str(self.frozen),
                                      *self._transport_args(name)], stdout=f, stderr=subprocess.STDOUT, env=env,
                                     start_new_session=True)
        self.procs[name] = _Proc(name, popen, log)
        self.startup.setdefault(name, {})["spawned_s"] = round(time.monotonic() - self.t0, 2)
        pids = {n: {"pid": p.popen.pid, "started": start_ticks(p.popen.pid)} for n, p in self.procs.items()}
        tmp = self.out / ".pids.json.tmp"
        try:
            tmp.write_text(json.dumps({"launcher": {"pid": os.getpid(), "started": start_ticks(os.getpid())},
                                       **pids}))
            os.replace(tmp, self.out / PIDS_FILE)
        except OSError as exc:  # a full disk: the process runs; only its resume guard is older
            if exc.errno not in UNRECOVERABLE:
                raise

    def _await_beats(self, names: list[str]) -> None:
        timeout = self.cfg.block.startup_timeout_s
        while not all(p in self.beats for p in names):
            self.read_health()
            for name in [*names, *self.actors]:  # an actor waiting at the gate must not have died
                if self.procs[name].popen.poll() is not None:
                    raise BlockError(f"{name} exited with code {self.procs[name].popen.returncode} during start-up:\n"
                                     f"{self.procs[name].tail()}")
            if time.monotonic() - self.t0 > timeout:
                missing = [p for p in names if p not in self.beats]
                raise BlockError(f"{', '.join(missing)} sent no heartbeat within {timeout:.0f} s "
                                 f"(block.startup_timeout_s; a loaded host starts slower); the last lines of "
                                 f"{self.procs[missing[0]].log}:\n{self.procs[missing[0]].tail(8)}")
            if self.interrupted:
                raise BlockError("interrupted")
            time.sleep(0.05)

    def start(self) -> None:
        cfg, out = self.cfg, self.out
        # Every process starts at once (none needs another to come up: imports and the cell's build
        # overlap, the learner on its own core); the local actors then wait at the start gate,
        # which opens once the learner, keeper and operators beat, so that no transition or state
        # goes unanswered. A restarted actor finds it open.
        self.gate.unlink(missing_ok=True)  # a resumed block's gate from its earlier run
        self._spawn("learner", ["hil.learner", "--out", str(out / "learner")])
        self._spawn("keeper", ["hil.budgets.keeper", "--card", str(out / "card.toml"), "--out", str(out / "keeper")])
        for op in self.operators:
            self._spawn(op, ["hil.operator.process", "--mode", cfg.operator.mode, "--actor", op[3:],
                             "--out", str(out / "operators" / op[3:])])
        quota = -(-cfg.block.total_env_steps // (len(self.actors) + len(self.remote)))
        for i, aid in enumerate(self.actors):
            self._spawn(aid, ["hil.actors", "--id", aid, "--out", str(out / "actors" / aid), "--steps", str(quota),
                              "--seed", str(seed_range("training").seed(i, cfg.block.seed))])
        self._await_beats(["learner", "keeper", *self.operators])
        self.gate.touch()
        self.startup["gate"] = {"opened_s": round(time.monotonic() - self.t0, 2)}
        self.roster.invite(self.frozen, quota, len(self.actors), self.run_id)
        self.echo(f"block {cfg.transport.block}: learner + {len(self.actors)} actors"
                  + (f" + {len(self.remote)} joining from other hosts" if self.remote else "")
                  + (f" + {cfg.operator.mode} operator per actor" if self.operators else "")
                  + f", {cfg.block.total_env_steps} env steps on {cfg.cell.slice} ({cfg.actor.mode} mode), "
                    f"output in {out}"
                  + (f"; the learner on CPU {_cores(self.layout['learner'])}, the rest on CPU "
                     f"{_cores(self.layout['others'])}" if self.layout else ""))

    # -- watch ----------------------------------------------------------------------------------
    def read_health(self) -> None:
        for hb in self.health.drain():
            self.beats[hb.proc] = hb.counters
            marks, now = self.startup.setdefault(hb.proc, {}), round(time.monotonic() - self.t0, 2)
            marks.setdefault("first_beat_s", now)
            work = hb.counters.get("steps") if hb.role == "actor" else hb.counters.get("updates") if hb.role == "learner" else 0
            if work and "first_work_s" not in marks:
                marks["first_work_s"] = now
            self.roster.heard(hb.proc)

    def _dead(self, name: str) -> int | None:
        """The exit code of a process that ended when it should not have, else None: the
        learner leaves only at the launcher's halt; the others may end with code 0."""
        if name in self.restart_at:
            return None
        rc = self.procs[name].popen.poll()
        return rc if rc is not None and (rc != 0 or name == "learner") else None

    def _unrecoverable(self, name: str, rc: int) -> None:
        """A fault no restart fixes (a full disk, a read-only or forbidden folder, a missing
        module): stop the block now, in one line that says what to do."""
        fault = FAULT_NAMES.get(rc)
        if fault is None:
            return
        if fault == "env failed":  # the process's last line names the env and what went wrong
            said = [line for line in self.procs[name].tail(5).splitlines() if line.startswith("hil ") and ": env " in line]
            raise BlockError(f"{name} stopped: " + (said[-1].split(": ", 1)[-1] if said else f"exit {rc}")
                             + f"; records so far are in {self.out}")
        args = self.args.get(name, [])
        folder = Path(args[args.index("--out") + 1]) if "--out" in args else self.out
        try:
            where = folder.relative_to(self.out)
        except ValueError:
            where = folder
        try:
            free = f"{shutil.disk_usage(self.out).free} bytes free"
        except OSError:
            free = "free space unknown"
        fix = {"disk full": "free space", "read-only file system": "make it writable",
               "permission denied": "give this user write access to it",
               "missing dependency": "run ./setup.sh"}[fault]
        raise BlockError(f"{fault} at {where} ({name} stopped, exit {rc}; {free}); records so far are intact; "
                         f"{fix} and run `hil block run --resume {self.out}`")

    def _restart_later(self, name: str, rc: int) -> None:
        """Schedule a restart after the backoff, or fail the block when the budget is spent."""
        self._unrecoverable(name, rc)
        proc, budget = self.procs[name], self.cfg.block.restarts
        if sum(self.restarts.values()) >= budget:
            raise BlockError(f"{name} exited with code {rc} and the block's restart budget ({budget}) is spent:\n"
                             f"{proc.tail()}")
        n = self.restarts[name] = self.restarts.get(name, 0) + 1
        delay = self.cfg.block.restart_backoff_s * 2 ** (n - 1)
        now = time.monotonic()
        self.restart_at[name] = now + delay
        event = {"t_s": round(now - self.t0, 2), "process": name, "exit_code": rc, "restart": n,
                 "backoff_s": delay, "log_tail": proc.tail(5)}
        with open(self.out / "restarts.jsonl", "a") as f:
            f.write(json.dumps(event) + "\n")
        self.echo(f"  RESTART: {name} exited with code {rc}; starting it again in {delay:.1f} s "
                  f"(restart {sum(self.restarts.values())} of {budget}; see {proc.log})")

    def _restart_due(self) -> None:
        now = time.monotonic()
        for name in [n for n, t in self.restart_at.items() if t <= now]:
            del self.restart_at[name]
            self.beats.pop(name, None)
            self._spawn(name, self.args[name])

    def _check(self) -> bool:
        """Restart a dead process (or raise BlockError when the budget is spent); raise for a
        block that cannot learn; True when all actors are done."""
        if self.interrupted:
            raise BlockError("interrupted (Ctrl-C or SIGTERM): processes stopped, records closed")
        for name in ("learner", "keeper", *self.operators, *self.actors):
            rc = self._dead(name)
            if rc is not None:
                self._restart_later(name, rc)
        self._restart_due()
        learner = self.procs["learner"]
        beat = self.beats.get("learner", {})
        refused = beat.get("rejected", {}).get("reward_version", 0)
        if refused >= _REFUSED_LIMIT and beat.get("received", 0) == 0:
            # Nothing would ever be learned: actors and learner disagree on the reward.
            raise BlockError(f"the learner refused all {refused} batches so far for their reward version "
                             f"(learner: {beat.get('reward_version', '?')}); actors and learner must run "
                             f"the same code and config — see {learner.log}")
        return (all(self.procs[a].popen.poll() == 0 for a in self.actors) and not self.restart_at
                and self.roster.done(self.beats))

    def watch(self) -> str:
        """Until every actor has finished: progress every 2 s, the keeper's halt noted. Returns the halt reason."""
        last_print = 0.0
        while True:
            self.read_health()
            for h in self.halts.poll():
                if h.by == "keeper" and not self.halt_reason.startswith("halted"):
                    self.halt_reason = f"halted by the keeper: {h.reason}"
                    self.echo(f"  HALT: {h.reason}; actors finish their step, hold and close their records")
            if self._check():
                return self.halt_reason
            now = time.monotonic()
            if now - last_print > 2.0:
                last_print = now
                self._progress(now)
                self._write_status(now)
            time.sleep(0.1)

    def _progress(self, now: float) -> None:
        total = {k: sum(self.beats.get(a, {}).get(k, 0) for a in self.actors + self.remote)
                 for k in ("sent_transitions", "episodes", "successes")}
        lb = self.beats.get("learner", {})
        waited = sum(self.beats.get(a, {}).get("flow_wait_s", 0.0) for a in self.actors + self.remote)
        eta, notes = self.progress.update(now, total["sent_transitions"], lb.get("updates", 0), waited)
        self.echo(f"  {now - self.t0:6.1f} s  steps {total['sent_transitions']:>6}/{self.cfg.block.total_env_steps}  "
                  f"episodes {total['episodes']:>4} (success {total['successes']}/{total['episodes']})  learner: "
                  f"received {lb.get('received', 0)} updates {lb.get('updates', 0)} v{lb.get('version', 0)}{eta}")
        for line in notes:
            self.echo(line)

    # -- stop -----------------------------------------------------------------------------------
    def finish(self) -> float:
        """The launcher's halt: the learner writes its final checkpoint; the rest leave. Returns wall-clock s."""
        self._sample_cpu()  # the last sample while every process still runs
        self.link.publish(self.keys.halt, Halt("launcher", "complete").to_bytes())
        learner = self.procs["learner"]
        if learner.popen.poll() is not None or "learner" in self.restart_at:
            raise BlockError(f"the learner was not running at the block's end:\n{learner.tail()}")
        try:
            learner.popen.wait(timeout=120)
        except subprocess.TimeoutExpired as exc:
            raise BlockError("learner did not finish its final checkpoint within 120 s") from exc
        if learner.popen.returncode != 0:
            raise BlockError(f"learner exited with code {learner.popen.returncode}:\n{learner.tail()}")
        for name in ("keeper", *self.operators):
            try:
                self.procs[name].popen.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.procs[name].popen.terminate()
        self.roster.write_statuses(self.beats)
        now = time.monotonic()
        self._write_status(now)
        return self.prior_wall_s + now - self.t0

    def _sample_cpu(self) -> dict[str, float]:
        return self.cpu.sample({n: p.popen.pid for n, p in self.procs.items() if p.popen.poll() is None})

    def _write_status(self, now: float) -> None:
        status = {"run": self.run_id, "bus_refused": bus_refusals(self.link), "restarts": self.restarts,
                  "cpu_layout": self.layout, "startup": self.startup, "cpu_s": self._sample_cpu(),
                  "wall_s": self.prior_wall_s + now - self.t0}
        tmp = self.out / ".launcher-status.json.tmp"
        try:
            tmp.write_text(json.dumps(status, indent=1))
            os.replace(tmp, self.out / "launcher-status.json")
        except OSError as exc:  # a full disk: the processes' own exits say so; this file can wait
            if exc.errno not in UNRECOVERABLE:
                raise

    def stop(self, sig=signal.SIGTERM, grace_s: float = 20.0) -> None:
        for p in self.procs.values():
            if p.popen.poll() is None:
                p.popen.send_signal(sig)
        deadline = time.monotonic() + grace_s
        for p in self.procs.values():
            try:
                p.popen.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.popen.kill()


def _cores(cores: list[int]) -> str:
    return ",".join(str(c) for c in cores)
