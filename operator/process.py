"""`hil operator --mode scripted|teleop|stub --actor ID`: attach a supervisor to an actor.

The operator reads `state/<actor>` and publishes on `operator/<actor>`; any mode can
be attached to any actor of a running block (give the block's zenoh endpoints with
--set transport.connect=[...] and its id with --set transport.block=...). In
lockstep (simulation) it answers every state; otherwise it ticks at the control rate.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import queue
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from hil.codec import CodecError, Rejections
from hil.config import HilConfig
from hil.proc import add_config_arguments, load_config_or_none, settle_gc, stop_on_signals
from hil.keys import Keys
from hil.messages import Heartbeat, KeeperAck
from hil.messages import ActorState
from hil.transport import Bus, Transport, open_transport

__all__ = ["run_operator", "main", "MODES"]
log = logging.getLogger("hil.operator")
MODES = ("scripted", "teleop", "stub")


def run_operator(cfg: HilConfig, actor_id: str, mode: str, out: Path | None = None, bus: Bus | None = None,
                 transport: Transport | None = None, stop: Callable[[], bool] = lambda: False,
                 script: str | None = None) -> dict:
    """Run until a halt, `stop()`, the window is closed, or (stub) the script is done and the
    actor is gone for 5 s. Returns (and writes to out/status.json) what it sent."""
    if mode not in MODES:
        raise ValueError(f"operator mode must be one of {MODES}, got {mode!r}")
    oc = cfg.operator
    own_transport = transport is None
    transport = transport or open_transport(cfg.transport, bus)
    keys = Keys(cfg.transport.block)
    states: queue.Queue = queue.Queue()
    halt: queue.Queue = queue.Queue()
    transport.subscribe(keys.state(actor_id), states)
    transport.subscribe(keys.halt, halt)
    budget: queue.Queue = queue.Queue()
    transport.subscribe(keys.keeper, budget)
    sender = f"op-{actor_id}"
    rejections = Rejections(f"operator {sender}")
    brain = core = stub = window = None
    if mode == "scripted":
        from hil.operator.scripted import ScriptedSupervisor

        brain = ScriptedSupervisor(sender, oc.supervisor, cfg.cell.action, skill=cfg.cell.skill)
    else:
        from hil.operator.teleop import StubScript, TeleopCore, load_stub_script

        if mode == "stub":
            os.environ["SDL_VIDEODRIVER"] = "dummy"  # the stub never needs a display
            script = script or oc.script
            if not script:
                raise ValueError("stub mode needs a script (operator.script or --script)")
            stub = StubScript(load_stub_script(script), time.time())
        core = TeleopCore(sender, oc)
        log.info(core.joystick_note)
        if oc.window:
            from hil.operator.window import TeleopWindow

            window = TeleopWindow(actor_id)
    period = 1.0 / cfg.cell.control_hz
    sent = replies = 0
    last_state: ActorState | None = None
    last_seen = time.monotonic()
    next_tick = time.monotonic()
    last_beat = 0.0
    try:
        while not stop() and halt.empty():
            incoming: list[ActorState] = []
            try:
                incoming.append(ActorState.from_bytes(states.get(timeout=0.05)[1]))
            except queue.Empty:
                pass
            except CodecError as exc:
                rejections.add("state", exc)
            while not states.empty():
                try:
                    incoming.append(ActorState.from_bytes(states.get_nowait()[1]))
                except CodecError as exc:
                    rejections.add("state", exc)
            now = time.monotonic()
            if incoming:
                last_seen = now
            if not oc.lockstep:  # realtime: one tick per control period, on the newest state
                if now < next_tick:
                    last_state = incoming[-1] if incoming else last_state
                    continue
                next_tick = max(now, next_tick + period)
                incoming = [incoming[-1] if incoming else last_state]
            for st in incoming:
                if st is not None:
                    last_state = st
                if brain is not None:
                    msgs = brain.on_state(st) if st is not None else []
                else:
                    if stub is not None:
                        stub.post_due(st, time.time())
                    msgs = core.tick(st)
                # Only the last message of a reply says which state it answers: a lockstep actor
                # goes on once it has it, and by then every earlier one has arrived (ordered).
                msgs = [replace(m, reply_to=-1) for m in msgs[:-1]] + msgs[-1:]
                for m in msgs:
                    transport.publish(keys.operator(actor_id), m.to_bytes())
                sent += len(msgs)
                replies += st is not None
            if window is not None:
                while not budget.empty():
                    try:
                        window.budget_line = f"budget left: {KeeperAck.from_bytes(budget.get_nowait()[1]).budget_left:.0%}"
                    except CodecError:
                        pass
                window.draw(last_state, core)
            if core is not None and core.quit:
                break
            if stub is not None and not stub.pending and now - last_seen > 5.0:
                break  # script done, actor gone
            if now - last_beat > 0.5:
                last_beat = now
                transport.publish(keys.health(sender), Heartbeat(sender, "operator", {"sent": sent}).to_bytes())
    finally:
        status = {"mode": mode, "actor": actor_id, "sent": sent, "replies": replies,
                  "rejected_states": dict(rejections.counts)}
        if brain is not None:
            status["triggers"] = brain.triggers
        if core is not None:
            status["joystick"] = core.joystick_note
            status["key_events"] = core.key_events
            status["kinds"] = {k: sum(m.kind == k for m in core.sent) for k in {m.kind for m in core.sent}}
        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
            (out / "status.json").write_text(json.dumps(status, indent=2))
        if window is not None:
            window.close()
        if own_transport:
            transport.close()
    return status


def main(argv: list[str] | None = None) -> int:
    from hil.operator.teleop import KEY_HELP

    p = argparse.ArgumentParser(
        prog="hil operator", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Attach a supervisor to one actor of a running block.\n\nmodes:\n"
                    "  scripted  watches the state stream, takes over on misalignment / force spike / stall\n"
                    "  teleop    a person at the keyboard (and joystick, if one is connected)\n"
                    "  stub      teleop driven by a JSON-lines event script (headless)\n\nteleop keys:" + KEY_HELP)
    p.add_argument("--mode", choices=MODES, required=True)
    p.add_argument("--actor", required=True, help="actor id, e.g. a0")
    add_config_arguments(p)
    p.add_argument("--script", default=None, help="stub mode: JSON-lines event script")
    p.add_argument("--out", type=Path, default=None, help="folder for status.json")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format=f"[operator {args.actor}] %(message)s")
    cfg = load_config_or_none("hil operator", args.config, args.overrides)
    if cfg is None:
        return 2
    stop = stop_on_signals()
    settle_gc()
    try:
        run_operator(cfg, args.actor, args.mode, args.out, stop=stop, script=args.script)
    except (ValueError, OSError) as exc:
        print(f"hil operator: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
