"""`hil operator --mode scripted|teleop|stub --actor ID`: attach a supervisor to an actor.

The operator reads `state/<actor>` and publishes on `operator/<actor>`; any mode can
be attached to any actor of a running block (give the block's zenoh endpoints with
--set transport.connect=[...] and its id with --set transport.block=...). In
lockstep (simulation) it answers every state; otherwise it ticks at the control rate.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

from hil.codec import Rejections
from hil.config import HilConfig
from hil.inbox import HaltListener, Inbox
from hil.keys import Keys
from hil.messages import ActorState, Heartbeat, KeeperAck
from hil.proc import process_main
from hil.transport import Bus, Transport, bus_refusals, open_transport
from hil.viewlog import ViewLog, is_live, live_viewer

__all__ = ["run_operator", "main", "MODES"]
log = logging.getLogger("hil.operator")
MODES = ("scripted", "teleop", "stub")


@dataclass
class _Supervisor:
    """One of: the scripted supervisor (`brain`), or the teleop core with an optional event
    script (`stub`) and window."""

    brain: object | None = None
    core: object | None = None
    stub: object | None = None
    window: object | None = None

    def answer(self, st: ActorState | None) -> list:
        if self.brain is not None:
            return self.brain.on_state(st) if st is not None else []
        if self.stub is not None:
            self.stub.post_due(st, time.time())
        return self.core.tick(st)

    def status(self) -> dict:
        out: dict = {}
        if self.brain is not None:
            out.update(self.brain.status() if hasattr(self.brain, "status") else {"triggers": self.brain.triggers})
        if self.core is not None:
            out["joystick"] = self.core.joystick_note
            out["key_events"] = self.core.key_events
            out["kinds"] = {k: sum(m.kind == k for m in self.core.sent) for k in {m.kind for m in self.core.sent}}
            out["refused_here"] = dict(self.core.counts)  # keys the window refused before the bus, by kind
            out["refusals_shown"] = list(self.core.refusals)
        return out


def _supervisor(cfg: HilConfig, actor_id: str, mode: str, sender: str, script: str | None) -> _Supervisor:
    oc = cfg.operator
    if mode == "scripted" and oc.supervisor.preset == "person":
        from hil.operator.person import PersonSupervisor

        seed = cfg.block.seed * 1000 + sum(map(ord, actor_id))  # one person per actor, reproducible
        return _Supervisor(brain=PersonSupervisor(sender, oc.supervisor, cfg.cell.action, 1.0 / cfg.cell.control_hz,
                                                  seed))
    if mode == "scripted":  # preset "oracle": the first wave's supervisor
        from hil.operator.scripted import ScriptedSupervisor

        return _Supervisor(brain=ScriptedSupervisor(sender, oc.supervisor, cfg.cell.action, skill=cfg.cell.skill))
    from hil.operator.teleop import StubScript, TeleopCore, load_stub_script

    stub = None
    if mode == "stub":
        if not os.environ.get("DISPLAY"):
            os.environ["SDL_VIDEODRIVER"] = "dummy"  # the stub needs no display (and shows its window where one is)
        script = script or oc.script
        if not script:
            raise ValueError("stub mode needs a script (operator.script or --script)")
        stub = StubScript(load_stub_script(script), time.time())
    elif oc.window:
        _display_or_headless()
    core = TeleopCore(sender, oc)
    log.info(core.joystick_note)
    window = None
    if oc.window:
        from hil.operator.window import TeleopWindow

        window = TeleopWindow(actor_id, oc.window_size)
        core.view_px = oc.view_px  # the actor renders the cameras for us from now on
    return _Supervisor(core=core, stub=stub, window=window)


def _display_or_headless() -> None:
    """Open the display for the teleop window, or fall back to the headless stub path (SDL's
    dummy driver: the window is drawn offscreen, no key reaches it) with one clear line."""
    import pygame

    try:
        pygame.display.init()
        pygame.display.set_mode((1, 1))  # proves a window can open (the real one follows)
        return
    except pygame.error as exc:
        reason = str(exc) or "no video device"
    pygame.display.quit()
    os.environ["SDL_VIDEODRIVER"] = "dummy"
    print(f"hil operator: the teleop window cannot open ({reason}; DISPLAY={os.environ.get('DISPLAY', '')!r}): "
          "falling back to the headless stub path, the window drawn offscreen and no keys read. "
          "Run it where a display is, or use --mode stub --script FILE.", file=sys.stderr, flush=True)


def run_operator(cfg: HilConfig, actor_id: str, mode: str, out: Path | None = None, bus: Bus | None = None,
                 transport: Transport | None = None, stop: Callable[[], bool] = lambda: False,
                 script: str | None = None, viz: str | None = None) -> dict:
    """Run until a halt, `stop()`, the window is closed, or (stub) the script is done and the
    actor is gone for 5 s. Returns (and writes to out/status.json) what it sent."""
    if mode not in MODES:
        raise ValueError(f"operator mode must be one of {MODES}, got {mode!r}")
    oc = cfg.operator
    own_transport = transport is None
    principal = f"{'safety' if oc.safety_credential else 'operator'}:{actor_id}"
    transport = transport or open_transport(cfg.transport, bus, principal=principal)
    keys = Keys(cfg.transport.block)
    sender = f"op-{actor_id}"
    rejections = Rejections(f"operator {sender}")
    states = Inbox(ActorState.from_bytes, rejections).subscribe(transport, keys.state(actor_id))
    halts = HaltListener(transport, keys, rejections)
    budget = Inbox(KeeperAck.from_bytes, rejections).subscribe(transport, keys.keeper)
    sup = _supervisor(cfg, actor_id, mode, sender, script)
    view = _live_view(viz, cfg, actor_id)
    period = 1.0 / cfg.cell.control_hz
    lockstep = oc.lockstep and mode != "teleop"  # a person's window runs at the control rate
    sent = replies = 0
    last_state: ActorState | None = None
    last_seen = next_tick = time.monotonic()
    last_beat = 0.0
    try:
        while not stop() and not halts.halted():
            incoming: list[ActorState | None] = states.drain(block_s=0.05)
            now = time.monotonic()
            if incoming:
                last_seen = now
            if not lockstep:  # realtime: one tick per control period, on the newest state
                if now < next_tick:
                    last_state = incoming[-1] if incoming else last_state
                    continue
                next_tick = max(now, next_tick + period)
                incoming = [incoming[-1] if incoming else last_state]
            for st in incoming:
                last_state = st if st is not None else last_state
                # Only the last message of a reply says which state it answers: a lockstep actor
                # goes on once it has it, and by then every earlier one has arrived (ordered).
                msgs = sup.answer(st)
                msgs = [replace(m, reply_to=-1) for m in msgs[:-1]] + msgs[-1:]
                for m in msgs:
                    transport.publish(keys.operator(actor_id), m.to_bytes())
                sent += len(msgs)
                replies += st is not None
            if view is not None and incoming and incoming[-1] is not None:
                view.operator_state(incoming[-1])
            if sup.window is not None:
                for ack in budget.drain():
                    sup.window.budget_line = f"budget left: {ack.budget_left:.0%}"
                sup.window.draw(last_state, sup.core)
                if sup.stub is not None and sup.stub.screenshots:
                    for name in sup.stub.screenshots:
                        sup.window.save((out or Path(".")) / "screens" / name)
                    sup.stub.screenshots = []
            if (sup.core is not None and sup.core.quit) or (
                    sup.stub is not None and not sup.stub.pending and now - last_seen > 5.0):
                break  # the window was closed, or the script is done and the actor gone
            if now - last_beat > 0.5:
                last_beat = now
                transport.publish(keys.health(sender), Heartbeat(sender, "operator", {"sent": sent}).to_bytes())
    finally:
        status = {"mode": mode, "actor": actor_id, "sent": sent, "replies": replies,
                  "rejected_states": dict(rejections.counts), "bus_refused": bus_refusals(transport), **sup.status()}
        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
            (out / "status.json").write_text(json.dumps(status, indent=2))
        if sup.window is not None:
            sup.window.close()
        if view is not None:
            view.close()
        if own_transport:
            transport.close()
    return status


def _live_view(viz: str | None, cfg: HilConfig, actor_id: str):
    """`--viz live[=URL]`: what this operator sees, streamed to a rerun viewer (`hil.viewlog`)."""
    if not viz:
        return None
    if not is_live(viz):
        raise ValueError(f"--viz must be live or live=rerun+http://HOST:PORT/proxy, got {viz!r}")

    url = live_viewer(viz, lambda line: print(f"hil operator: {line}", file=sys.stderr, flush=True))
    return ViewLog.live(url, cfg.transport.block, f"operator {actor_id}") if url else None


def _add_arguments(p) -> None:
    p.add_argument("--mode", choices=MODES, required=True)
    p.add_argument("--actor", required=True, help="actor id, e.g. a0")
    p.add_argument("--script", default=None, help="stub mode: JSON-lines event script")
    p.add_argument("--out", type=Path, default=None, help="folder for status.json (and stub screenshots)")
    p.add_argument("--viz", default=None, metavar="live[=URL]",
                   help="stream what this operator sees (cameras, force, authority, phase) to a rerun viewer: "
                        "spawned, or at rerun+http://HOST:PORT/proxy")


def _run(cfg: HilConfig, args, stop) -> int:
    run_operator(cfg, args.actor, args.mode, args.out, stop=stop, script=args.script, viz=args.viz)
    return 0


def main(argv: list[str] | None = None) -> int:
    from hil.operator.teleop import KEY_HELP

    description = ("Attach a supervisor to one actor of a running block.\n\nmodes:\n"
                   "  scripted  watches the state stream, takes over on misalignment / force spike / stall\n"
                   "  teleop    a person at the keyboard (and joystick, if one is connected)\n"
                   "  stub      teleop driven by a JSON-lines event script (headless)\n\nteleop keys:" + KEY_HELP)
    return process_main("hil operator", description, _add_arguments, _run, argv,
                        log_name=lambda a: f"operator {a.actor}", usage_errors=(ValueError, OSError))


if __name__ == "__main__":
    sys.exit(main())
