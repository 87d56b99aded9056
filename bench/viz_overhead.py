"""What the supervisor's view and the live rerun stream cost the control step, beyond the
rendering itself (issue 22's goal: ≤ 5 %).

One actor loop (the nominal skill on 'nominal', the MCAP recorder and the operator link
attached, as in a block) runs interleaved rounds of the same seeds in four settings:

    base      no view asked, no live stream
    view      an operator asks for the cameras every step (`OperatorMessage.view`): the actor
              renders front + wrist at --view-px, projects the marks and publishes them in its
              state (in-process bus)
    live      the live view streams every step to rerun's own headless sink
              (`rerun --port P --save FILE`), with frames rendered every --camera-every steps
    view+live both

Reported per setting: ms per step, the rendering's share (timed inside the hooks), and the
ratio (step − rendering) / base step.

    python bench/viz_overhead.py [--episodes 6] [--rounds 3] [--view-px 224] [--camera-every 10]
"""

from __future__ import annotations

import argparse
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import hil  # noqa: F401  (selects the GL backend before MuJoCo loads)

from hil.actors.authority import AuthorityGate
from hil.actors.build import make_components
from hil.actors.evaluate import recording_loop
from hil.actors.hooks import ActorHook, StepStart
from hil.actors.liveview import LiveView
from hil.actors.recording import Recorder
from hil.actors.supervision import OperatorLink
from hil.cell.protocol import cell_of, viewable_cell_of
from hil.config import load_config
from hil.keys import Keys
from hil.messages import OperatorMessage
from hil.transport import Bus
from hil.viewlog import ViewLog


class AttachedOperator(ActorHook):
    """Stands in for an operator that watches with its window open: one message per state
    asking for the cameras (what TeleopCore sends)."""

    RANK = {"before": 29}  # just before the operator link listens

    def __init__(self, gate: AuthorityGate, view_px: int) -> None:
        self.gate, self.view_px, self.seq = gate, view_px, 0

    def before(self, step: StepStart) -> StepStart:
        self.seq += 1
        msg = OperatorMessage("op-bench", self.seq, time.time(), "supervisor", "watch", step.t, view=self.view_px)
        self.gate.inbox.put(("k", msg.to_bytes()))
        return step


def _sink(path: Path) -> tuple[subprocess.Popen, str]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rerun = str(Path(sys.executable).with_name("rerun"))
    proc = subprocess.Popen([rerun, "--bind", "127.0.0.1", "--port", str(port), "--save", str(path)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    for _ in range(100):
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return proc, url
        except OSError:
            time.sleep(0.1)
    raise RuntimeError("rerun sink did not start")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--view-px", type=int, default=224)
    ap.add_argument("--camera-every", type=int, default=10)
    args = ap.parse_args()
    cfg = load_config(overrides=["cell.slice=nominal", "actor.mode=nominal", "operator.mode=stub",
                                 "operator.lockstep=false"])
    cfg = replace(cfg, viz=replace(cfg.viz, camera_every=args.camera_every))
    env, safety, base, slot = make_components(cfg)
    bus, keys = Bus(), Keys(cfg.transport.block)
    settings = ("base", "view", "live", "view+live")
    best = {k: (float("inf"), 0.0) for k in settings}  # (ms per step, rendering ms per step) of the best round
    with tempfile.TemporaryDirectory() as tmp:
        sink, url = _sink(Path(tmp) / "live.rrd")
        try:
            for r in range(args.rounds):
                for setting in settings:
                    loop = recording_loop("a0", env, cfg, safety, base, slot, Path(tmp) / f"{setting}-{r}", 1000)
                    gate = AuthorityGate("a0", cfg.operator)
                    link = OperatorLink("a0", gate, cfg.operator, bus.transport(), keys, loop.events, cell_of(env),
                                        0.1, viewable=viewable_cell_of(env), force_limit_n=60.0,
                                        clock=lambda: float("inf"))  # realtime, but never wait for the tick
                    hooks = [*loop.hooks.hooks, link]
                    if "view" in setting:
                        hooks.append(AttachedOperator(gate, args.view_px))
                    live = None
                    if "live" in setting:
                        recorder = next(h for h in hooks if isinstance(h, Recorder))
                        live = LiveView("a0", ViewLog.live(url, "bench", "bench"), cfg.viz, recorder, loop.events,
                                        viewable_cell_of(env), link)
                        hooks.append(live)
                    loop.attach(hooks)
                    t0, steps = time.perf_counter(), 0
                    for i in range(args.episodes):
                        steps += loop.run_episode(i + 1, 1000 + i).steps
                    if live is not None:
                        live.view.close()
                    wall = time.perf_counter() - t0
                    render = link.view_s + (live.render_s if live is not None else 0.0)
                    ms, render_ms = 1e3 * wall / steps, 1e3 * render / steps
                    if ms - render_ms < best[setting][0] - best[setting][1]:
                        best[setting] = (ms, render_ms)
        finally:
            sink.send_signal(signal.SIGINT)
            sink.wait(20)
    env.close()
    base_ms = best["base"][0]
    print(f"nominal skill on 'nominal', {args.episodes} episodes × {args.rounds} interleaved rounds (best round); "
          f"view {args.view_px} px every step, live frames every {args.camera_every} steps at {cfg.viz.camera_px} px:")
    print(f"  {'setting':10s} {'ms/step':>8s} {'render ms':>10s} {'(step − render) / base':>24s}")
    for setting in settings:
        ms, render_ms = best[setting]
        print(f"  {setting:10s} {ms:8.3f} {render_ms:10.3f} {(ms - render_ms) / base_ms:24.3f}")


if __name__ == "__main__":
    main()
