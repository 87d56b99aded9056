"""Takeover latency in realtime mode, over real zenoh between two processes.

An actor (this process, nominal skill, 10 Hz on the wall clock) and `hil operator --mode
stub` (a separate process: the teleop code path, pygame events posted under SDL's dummy
driver) on loopback. The stub presses T (takeover) and, 0.35 s later, H (handback) every
`--every` seconds. Latency = the actor's `human_recovery` event (first operator action
sent to the controller) − the teleop's pygame key event, both on the wall clock.

    python bench/takeover.py [--takeovers 40] [--every 0.73] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import hil  # noqa: F401
import numpy as np

from hil.actors.authority import AuthorityGate
from hil.actors.build import make_components
from hil.actors.hooks import Events
from hil.actors.loop import ActorLoop
from hil.config import load_config, to_toml
from hil.events import AuthorityEvent
from hil.keys import Keys
from hil.actors.supervision import OperatorLink
from hil.inbox import HaltListener
from hil.transport import ZenohTransport, free_ports


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--takeovers", type=int, default=40)
    ap.add_argument("--every", type=float, default=0.73, help="seconds between takeovers (not a multiple of 0.1)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="hil-opbench-"))
    script = tmp / "script.jsonl"
    with open(script, "w") as f:
        for k in range(args.takeovers):
            t0 = 2.0 + k * args.every
            f.write(json.dumps({"t": t0, "key": "t"}) + "\n" + json.dumps({"t": t0 + 0.35, "key": "h"}) + "\n")
    p_actor, p_op = free_ports(2)
    cfg = load_config(overrides=[
        "cell.slice=nominal", "actor.mode=nominal", "operator.mode=stub", "operator.lockstep=false",
        "cell.max_episode_steps=400", "transport.block=opbench",
        f'transport.listen=["tcp/127.0.0.1:{p_actor}"]', f'transport.connect=["tcp/127.0.0.1:{p_op}"]'])
    cfg_file = tmp / "config.toml"
    cfg_file.write_text(to_toml(cfg))
    op = subprocess.Popen(
        [sys.executable, "-m", "hil.operator.process", "--mode", "stub", "--actor", "a0", "--config", str(cfg_file),
         "--script", str(script), "--out", str(tmp / "op"), "--set", f'transport.listen=["tcp/127.0.0.1:{p_op}"]',
         "--set", f'transport.connect=["tcp/127.0.0.1:{p_actor}"]'],
        env={"PYTHONSAFEPATH": "1", "SDL_VIDEODRIVER": "dummy", "PATH": "/usr/bin:/bin"})
    transport = ZenohTransport(cfg.transport)
    env, safety, base, slot = make_components(cfg)
    gate = AuthorityGate("a0", cfg.operator)
    keys = Keys("opbench")
    transport.subscribe(keys.operator("a0"), gate.inbox)
    loop = ActorLoop("a0", env, cfg.actor, safety, base, slot, seed=0,
                     halt=HaltListener(transport, keys, slot.rejections).halted)
    loop.events = Events("a0", transport, keys)
    loop.attach([OperatorLink("a0", gate, cfg.operator, transport, keys, loop.events, env.unwrapped,
                              1.0 / cfg.cell.control_hz, halted=loop.halt_requested)])
    duration = 2.0 + args.takeovers * args.every + 1.0
    stop_at = time.monotonic() + duration
    timer = threading.Timer(duration + 1.0, lambda: setattr(loop, "halted", True))
    timer.start()
    episode = 0
    print(f"realtime actor at {cfg.cell.control_hz:.0f} Hz for {duration:.0f} s, {args.takeovers} takeovers ...")
    while time.monotonic() < stop_at and not loop.halted:
        episode += 1
        loop.run_episode(episode, episode)
    timer.cancel()
    op.wait(timeout=30)
    transport.close()
    status = json.loads((tmp / "op" / "status.json").read_text())
    presses = [t for t, key in status["key_events"] if key == "t"]
    recoveries = [e for e in loop.events.log if isinstance(e, AuthorityEvent) and e.kind == "human_recovery"]
    requests = [e for e in loop.events.log if isinstance(e, AuthorityEvent) and e.kind == "intervention_request"]
    # Match each recovery to the last key press before its request's stamp.
    lat, transport_lat = [], []
    for req, rec in zip(requests, recoveries):
        press = max((t for t in presses if t <= req.stamp + 1e-6), default=None)
        if press is not None:
            lat.append(rec.wall_time - press)
        transport_lat.append(req.wall_time - req.stamp)
    lat_ms = np.array(lat) * 1e3
    out = {"takeovers_pressed": len(presses), "takeovers_accepted": len(requests),
           "takeover_latency_ms": {"p50": float(np.percentile(lat_ms, 50)), "p99": float(np.percentile(lat_ms, 99)),
                                   "max": float(lat_ms.max())},
           "message_to_actor_ms_p50": float(np.percentile(np.array(transport_lat) * 1e3, 50)),
           "control_period_ms": 1e3 / cfg.cell.control_hz}
    print(f"takeovers pressed {len(presses)}, accepted {len(requests)}")
    print(f"key event → first operator action sent: p50 {out['takeover_latency_ms']['p50']:.1f} ms, "
          f"p99 {out['takeover_latency_ms']['p99']:.1f} ms, max {out['takeover_latency_ms']['max']:.1f} ms "
          f"(goal p99 ≤ {out['control_period_ms']:.0f} ms)")
    print(f"operator message stamp → actor processed: p50 {out['message_to_actor_ms_p50']:.2f} ms")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
