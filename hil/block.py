"""`hil block run CONFIG --out DIR`: start a learner and N actors as processes on one
zenoh session config, watch them, stop them cleanly, and write the block's summary.

Output: DIR/config.toml (frozen) and config.sha256, DIR/demos/ (when the block
records its own), DIR/actors/<id>/episodes/*.mcap + status.json,
DIR/learner/checkpoints/, DIR/learner/replay/, DIR/summary.json.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

from hil.codec import CodecError
from hil.config import config_hash, load_config, to_toml
from hil.keys import Keys
from hil.messages import Halt, Heartbeat
from hil.transport import ZenohTransport

__all__ = ["BlockError", "run_block", "free_ports"]


_REFUSED_LIMIT = 20  # batches refused for their reward version, with none accepted: the block cannot learn


class BlockError(RuntimeError):
    """A block that could not complete: a process died, timed out, or was interrupted."""


def free_ports(n: int) -> list[int]:
    socks, ports = [], []
    for _ in range(n):
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        socks.append(s)
        ports.append(s.getsockname()[1])
    for s in socks:
        s.close()
    return ports


@dataclass
class _Proc:
    name: str
    popen: subprocess.Popen
    log: Path


def _endpoints(ports: list[int]) -> list[str]:
    return [f"tcp/127.0.0.1:{p}" for p in ports]


def _spawn(name: str, args: list[str], log: Path) -> _Proc:
    env = {**os.environ, "PYTHONSAFEPATH": "1", "PYTHONUNBUFFERED": "1"}
    log.parent.mkdir(parents=True, exist_ok=True)
    f = open(log, "w")
    popen = subprocess.Popen([sys.executable, "-m", *args], stdout=f, stderr=subprocess.STDOUT, env=env,
                             start_new_session=True)
    return _Proc(name, popen, log)


def _tail(path: Path, n: int = 15) -> str:
    try:
        return "\n".join(path.read_text().splitlines()[-n:])
    except OSError:
        return ""


def _card_file_hash(path: Path) -> str:
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def run_block(config: Path | None, out: Path, overrides: list[str] | None = None, echo=print,
              card_path: Path | None = None, viz: str | None = None) -> dict:
    from hil.actors.evaluate import evaluate
    from hil.budgets.card import DEFAULT_CARD, card_hash, load_card
    from hil.budgets.report import build_report, write_report
    from hil.config import ConfigError

    cfg = load_config(config, overrides or [])
    card_path = Path(card_path or DEFAULT_CARD)
    try:
        card = load_card(card_path)
    except ConfigError as exc:
        raise BlockError(str(exc)) from exc
    out = Path(out)
    if (out / "summary.json").exists() or (out / "report").exists():
        raise BlockError(f"{out} already holds a finished block; choose another --out (runs are never overwritten)")
    out.mkdir(parents=True, exist_ok=True)
    # The card is frozen here: its failure slice, baseline and evaluation size rule the block.
    card_bytes_hash = _card_file_hash(card_path)
    (out / "card.toml").write_bytes(card_path.read_bytes())
    (out / "card.sha256").write_text(card_hash(card) + "\n")
    for field_name, mine, theirs in (("cell.slice", cfg.cell.slice, card.failure_slice),
                                     ("block.baseline", cfg.block.baseline, card.baseline),
                                     ("block.eval_episodes", cfg.block.eval_episodes, card.eval_episodes)):
        if mine != theirs:
            echo(f"card sets {field_name} = {theirs} (the config said {mine!r})")
    cfg = replace(cfg, cell=replace(cfg.cell, slice=card.failure_slice),
                  block=replace(cfg.block, baseline=card.baseline, eval_episodes=card.eval_episodes))
    echo(f"card {card.id} v{card.version} ({card_hash(card)[:12]}): evaluating the baseline on "
         f"{card.failure_slice} ({card.eval_episodes} episodes) ...")
    baseline = evaluate(cfg, card.baseline, card.failure_slice, card.eval_episodes, out_dir=out / "eval" / "baseline")
    echo(f"baseline {baseline.rate:.2f} [{baseline.ci95[0]:.2f}, {baseline.ci95[1]:.2f}] "
         f"(KPI {card.thresholds.kpi_success:.2f})")
    if baseline.rate >= card.thresholds.kpi_success:
        echo("the baseline meets the card's KPI: NO_RL, no interaction budget spent on training")
        report = build_report(out, card, None, "no_rl: the baseline meets the KPI before training",
                              1.0 / cfg.cell.control_hz, card_hash(card))
        path = write_report(out, report)
        echo(f"verdict {report['verdict']}\nreport: {path}")
        return {"verdict": report["verdict"], "report": str(path)}
    n = cfg.block.actors
    if n < 1:
        raise BlockError("block.actors must be at least 1")
    if cfg.reward.classifier:  # refuse a classifier the challenge set did not admit, before anything runs
        from hil.rewards.challenge import AdmissionError, admission
        from hil.rewards.frames import CAMERAS

        try:
            admission(Path(cfg.reward.classifier))
        except AdmissionError as exc:
            raise BlockError(f"reward classifier refused: {exc}") from exc
        cameras = tuple(dict.fromkeys((*cfg.cell.cameras.names, *CAMERAS)))
        cfg = replace(cfg, cell=replace(cfg.cell, cameras=replace(cfg.cell.cameras, names=cameras)))
    block_id = f"b{int(time.time()) % 100000:05d}{os.getpid() % 1000:03d}"
    if cfg.block.demo_episodes > 0 and not cfg.block.demos:
        from hil.actors.evaluate import record_demos

        echo(f"recording {cfg.block.demo_episodes} successful nominal-skill demos on {cfg.cell.slice} ...")
        record_demos(cfg, out / "demos", cfg.block.demo_episodes, only_success=True, seed=cfg.block.seed + 777)
        cfg = replace(cfg, block=replace(cfg.block, demos=str(out / "demos")))
    cfg = replace(cfg, transport=replace(cfg.transport, block=block_id), block=replace(cfg.block, keeper=True))
    frozen = out / "config.toml"
    frozen.write_text(to_toml(cfg))
    (out / "config.sha256").write_text(config_hash(cfg) + "\n")

    operators = [] if cfg.operator.mode == "none" else [f"op-a{i}" for i in range(n)]
    ports = free_ports(n + 3 + len(operators))  # learner, launcher, keeper, actors, operators
    names = ["learner", "launcher", "keeper", *[f"a{i}" for i in range(n)], *operators]
    ep = dict(zip(names, _endpoints(ports)))

    def transport_args(name: str) -> list[str]:
        others = [v for k, v in ep.items() if k != name]
        return ["--set", f"transport.listen={json.dumps([ep[name]])}", "--set", f"transport.connect={json.dumps(others)}"]

    me = ZenohTransport(replace(cfg.transport, listen=(ep["launcher"],),
                                connect=tuple(v for k, v in ep.items() if k != "launcher")))
    keys = Keys(block_id)
    health: queue.Queue = queue.Queue()
    me.subscribe(keys.all_health, health)
    halts: queue.Queue = queue.Queue()
    me.subscribe(keys.halt, halts)
    halt_reason = {"text": "complete: env-step quota reached", "by": ""}
    procs: dict[str, _Proc] = {}
    beats: dict[str, dict] = {}
    t0 = time.monotonic()
    interrupted = {"flag": False}
    # SIGTERM (kill, timeout, a scheduler) stops the block like Ctrl-C: the processes run in
    # their own sessions, so a launcher that just died would leave them running.
    old_handlers = {sig: signal.signal(sig, lambda s, f: interrupted.__setitem__("flag", True))
                    for sig in (signal.SIGINT, signal.SIGTERM)}

    def read_health() -> None:
        while True:
            try:
                _, payload = health.get_nowait()
            except queue.Empty:
                return
            try:
                hb = Heartbeat.from_bytes(payload)
                beats[hb.proc] = hb.counters
            except CodecError:
                pass

    def stop_all(sig=signal.SIGTERM, grace_s: float = 20.0) -> None:
        for p in procs.values():
            if p.popen.poll() is None:
                p.popen.send_signal(sig)
        deadline = time.monotonic() + grace_s
        for p in procs.values():
            try:
                p.popen.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.popen.kill()

    try:
        procs["learner"] = _spawn("learner", ["hil.learner", "--config", str(frozen), "--out", str(out / "learner"),
                                              *transport_args("learner")], out / "logs" / "learner.log")
        while "learner" not in beats:
            read_health()
            if procs["learner"].popen.poll() is not None:
                raise BlockError(f"learner exited with code {procs['learner'].popen.returncode} during start-up:\n"
                                 f"{_tail(procs['learner'].log)}")
            if time.monotonic() - t0 > cfg.block.startup_timeout_s:
                raise BlockError(f"learner sent no heartbeat within {cfg.block.startup_timeout_s:.0f} s")
            if interrupted["flag"]:
                raise BlockError("interrupted")
            time.sleep(0.05)
        procs["keeper"] = _spawn("keeper", ["hil.budgets.keeper", "--config", str(frozen), "--card",
                                            str(out / "card.toml"), "--out", str(out / "keeper"),
                                            *transport_args("keeper")], out / "logs" / "keeper.log")
        for op in operators:  # before the actors, so that no state goes unanswered
            procs[op] = _spawn(op, ["hil.operator.process", "--mode", cfg.operator.mode, "--actor", op[3:],
                                    "--config", str(frozen), "--out", str(out / "operators" / op[3:]),
                                    *transport_args(op)], out / "logs" / f"{op}.log")
        while not all(p in beats for p in ("keeper", *operators)):
            read_health()
            for op in ("keeper", *operators):
                if procs[op].popen.poll() is not None:
                    raise BlockError(f"operator {op} exited with code {procs[op].popen.returncode} during start-up:\n"
                                     f"{_tail(procs[op].log)}")
            if time.monotonic() - t0 > cfg.block.startup_timeout_s:
                raise BlockError(f"keeper/operators sent no heartbeat within {cfg.block.startup_timeout_s:.0f} s")
            if interrupted["flag"]:
                raise BlockError("interrupted")
            time.sleep(0.05)
        quota = -(-cfg.block.total_env_steps // n)
        for i in range(n):
            aid = f"a{i}"
            procs[aid] = _spawn(aid, ["hil.actors", "--config", str(frozen), "--id", aid, "--out",
                                      str(out / "actors" / aid), "--steps", str(quota),
                                      "--seed", str(cfg.block.seed * 1000 + i), *transport_args(aid)],
                                out / "logs" / f"{aid}.log")
        echo(f"block {block_id}: learner + {n} actors"
             + (f" + {cfg.operator.mode} operator per actor" if operators else "")
             + f", {cfg.block.total_env_steps} env steps on {cfg.cell.slice} ({cfg.actor.mode} mode), output in {out}")
        last_print = 0.0
        while True:
            read_health()
            if interrupted["flag"]:
                raise BlockError("interrupted (Ctrl-C or SIGTERM): processes stopped, records closed")
            while not halts.empty():
                try:
                    h = Halt.from_bytes(halts.get_nowait()[1])
                except CodecError:
                    continue
                if h.by == "keeper" and not halt_reason["by"]:
                    halt_reason.update(text=f"halted by the keeper: {h.reason}", by="keeper")
                    echo(f"  HALT: {h.reason}; actors finish their step, hold and close their records")
            for op in ("keeper", *operators):
                if procs[op].popen.poll() is not None and procs[op].popen.returncode != 0:
                    raise BlockError(f"{op} exited with code {procs[op].popen.returncode}:\n"
                                     f"{_tail(procs[op].log)}")
            done = [a for a in procs if a not in operators and a not in ("learner", "keeper")
                    and procs[a].popen.poll() is not None]
            for a in done:
                if procs[a].popen.returncode != 0:
                    raise BlockError(f"actor {a} exited with code {procs[a].popen.returncode}:\n{_tail(procs[a].log)}")
            if procs["learner"].popen.poll() is not None:
                raise BlockError(f"learner exited with code {procs['learner'].popen.returncode} mid-block:\n"
                                 f"{_tail(procs['learner'].log)}")
            learner = beats.get("learner", {})
            refused = learner.get("rejected", {}).get("reward_version", 0)
            if refused >= _REFUSED_LIMIT and learner.get("received", 0) == 0:
                # Nothing would ever be learned: actors and learner disagree on the reward.
                raise BlockError(f"the learner refused all {refused} batches so far for their reward version "
                                 f"(learner: {learner.get('reward_version', '?')}); actors and learner must run "
                                 f"the same code and config — see {out / 'logs' / 'learner.log'}")
            if len(done) == n:
                break
            now = time.monotonic()
            if now - last_print > 2.0:
                last_print = now
                sent = sum(beats.get(f"a{i}", {}).get("sent_transitions", 0) for i in range(n))
                eps = sum(beats.get(f"a{i}", {}).get("episodes", 0) for i in range(n))
                succ = sum(beats.get(f"a{i}", {}).get("successes", 0) for i in range(n))
                lb = beats.get("learner", {})
                echo(f"  {now - t0:6.1f} s  steps {sent:>6}/{cfg.block.total_env_steps}  episodes {eps:>4} "
                     f"(success {succ}/{eps})  learner: received {lb.get('received', 0)} updates "
                     f"{lb.get('updates', 0)} v{lb.get('version', 0)}")
            time.sleep(0.1)
        me.publish(keys.halt, Halt("launcher", "complete").to_bytes())
        try:
            procs["learner"].popen.wait(timeout=120)
        except subprocess.TimeoutExpired as exc:
            raise BlockError("learner did not finish its final checkpoint within 120 s") from exc
        if procs["learner"].popen.returncode != 0:
            raise BlockError(f"learner exited with code {procs['learner'].popen.returncode}:\n"
                             f"{_tail(procs['learner'].log)}")
        for op in ("keeper", *operators):
            try:
                procs[op].popen.wait(timeout=10)
            except subprocess.TimeoutExpired:
                procs[op].popen.terminate()
    except BlockError:
        stop_all()
        raise
    finally:
        for sig, handler in old_handlers.items():
            signal.signal(sig, handler)
        me.close()
    wall = time.monotonic() - t0
    from hil.block_summary import write_summary

    summary = write_summary(cfg, out, wall, echo, baseline=baseline)
    if _card_file_hash(card_path) != card_bytes_hash:
        raise BlockError(f"the card {card_path} changed while the block ran: results kept in {out}, no report; "
                         f"an edited card is a new version and needs a new block")
    report = build_report(out, card, summary, halt_reason["text"], 1.0 / cfg.cell.control_hz, card_hash(card))
    path = write_report(out, report)
    echo(f"verdict {report['verdict']}: " + "; ".join(report["reasons"]))
    if viz:
        from hil.budgets.viz import write_rerun

        echo(f"rerun: {write_rerun(out, viz)}")
    echo(f"report: {path}")
    return {**summary, "verdict": report["verdict"], "report": str(path)}
