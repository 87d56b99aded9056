"""What the supervisor's view and the live rerun stream cost the control step, beyond the
rendering itself (issue 22's goal: ≤ 5 %).

One actor loop (the nominal skill on 'nominal', the MCAP recorder and the operator link
attached, as in a block) runs interleaved rounds of the same seeds in four settings:

    base      no view asked, no live stream
    render-view  control: the view's cameras rendered every step and thrown away (what the
              rendering itself costs, its effect on the next physics step included)
    render-live  control: the live view's frames rendered every N steps and thrown away
    view      an operator asks for the cameras every step (`OperatorMessage.view`): the actor
              renders front + wrist at --view-px, projects the marks and publishes them in its
              state (in-process bus)
    live      the live view streams every step to rerun's own headless sink
              (`rerun --port P --save FILE`), with frames rendered every --camera-every steps
    view+live both

Reported per setting (best round by non-rendering time):
- ms per step and the rendering's part of it (timed inside the hooks);
- (step − rendering) / base step, and the same against the render-only control (view and
  view+live against render-view, live against render-live): what the view and the stream
  cost beyond the rendering itself and what it does to the physics steps after it (caches);
- "ours": the view's and the stream's own code, timed where it runs (projecting the marks,
  encoding and publishing the larger state, the rerun calls), in ms per step.
Then the same pieces timed alone on warm caches. view+live streams the supervisor's frames
every N steps without rendering them again.

    python bench/viz_overhead.py [--episodes 10] [--rounds 4] [--view-px 224] [--camera-every 10]
"""

from __future__ import annotations

import argparse
import os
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


class RenderOnly(ActorHook):
    """A control: render `px` views every `every` steps and throw them away."""

    RANK = {"after": 46}

    def __init__(self, cell, px: int, every: int) -> None:
        self.cell, self.px, self.every, self.render_s = cell, px, every, 0.0

    def after(self, step):
        if step.t % self.every == 0:
            t0 = time.perf_counter()
            self.cell.render_views(("front", "wrist"), self.px)
            self.render_s += time.perf_counter() - t0
        return step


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
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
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
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--view-px", type=int, default=224)
    ap.add_argument("--camera-every", type=int, default=10)
    args = ap.parse_args()
    cfg = load_config(overrides=["cell.slice=nominal", "actor.mode=nominal", "operator.mode=stub",
                                 "operator.lockstep=false"])
    cfg = replace(cfg, viz=replace(cfg.viz, camera_every=args.camera_every))
    env, safety, base, slot = make_components(cfg)
    bus, keys = Bus(), Keys(cfg.transport.block)
    settings = ("base", "render-view", "view", "render-live", "live", "view+live")
    best: dict[str, dict] = {}  # per setting, the round with the least non-rendering time (ms per step)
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
                    control = None
                    if setting.startswith("render-"):
                        control = (RenderOnly(viewable_cell_of(env), args.view_px, 1) if setting == "render-view" else
                                   RenderOnly(viewable_cell_of(env), cfg.viz.camera_px, args.camera_every))
                        hooks.append(control)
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
                    render = link.view_s + (live.render_s if live is not None else 0.0) + (
                        control.render_s if control is not None else 0.0)
                    per = lambda x: 1e3 * x / steps  # noqa: E731
                    row = {"ms": per(wall), "render": per(render), "marks": per(link.marks_s),
                           "publish": per(link.publish_s), "log": per(live.log_s) if live is not None else 0.0}
                    if setting not in best or row["ms"] - row["render"] < best[setting]["ms"] - best[setting]["render"]:
                        best[setting] = row
        finally:  # the wrapper and the binary it starts: the whole group
            os.killpg(sink.pid, signal.SIGINT)
            sink.wait(20)
    env.close()
    base = best["base"]
    print(f"nominal skill on 'nominal', {args.episodes} episodes × {args.rounds} interleaved rounds (best round); "
          f"view {args.view_px} px every step, live frames every {args.camera_every} steps at {cfg.viz.camera_px} px:")
    control = {"view": "render-view", "view+live": "render-view", "live": "render-live"}
    print(f"  {'setting':12s} {'ms/step':>8s} {'render ms':>10s} {'(step − render) / base':>23s} "
          f"{'… / control':>12s} {'ours ms':>8s}")
    for setting in settings:
        r = best[setting]
        rest = r["ms"] - r["render"]
        c = best.get(control.get(setting, ""))
        vs = f"{rest / (c['ms'] - c['render']):12.3f}" if c else " " * 12
        ours = r["marks"] + r["publish"] - base["publish"] + r["log"]
        print(f"  {setting:12s} {r['ms']:8.3f} {r['render']:10.3f} {rest / base['ms']:23.3f} {vs} {ours:8.3f}")
    print("  warm-cache timings of the pieces (µs per step; base step "
          f"{1e3 * base['ms']:.0f} µs):")
    for name, us in _pieces(env, args.view_px).items():
        print(f"    {name:44s} {us:7.1f}  ({us / (1e3 * base['ms']):.1%} of the base step)")


def _pieces(env, view_px: int) -> dict[str, float]:
    """The view's and the stream's own work, each timed alone (µs)."""
    import numpy as np

    from hil.messages import ActorState

    cell = viewable_cell_of(env)
    env.reset(seed=1)
    state = np.zeros(25, np.float32)
    views = cell.render_views(("front", "wrist"), view_px)
    marks = cell.view_marks(("front", "wrist"), view_px)
    plain = ActorState("a0", 1, 3, "descend", "policy", False, 1.0, time.time(), state, state)
    shown = ActorState("a0", 1, 3, "descend", "policy", False, 1.0, time.time(), state, state, views,
                       proposal=(0.0,) * 4, sent=(0.0,) * 4, force_limit_n=60.0, marks=marks)

    def us(fn, n: int = 300) -> float:
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        return 1e6 * (time.perf_counter() - t0) / n

    view = ViewLog.to_file(str(Path(tempfile.mkdtemp()) / "pieces.rrd"), "bench")
    step = {"next_obs": [0.5, 0.0, 0.1], "force_n": 3.0, "reward": 0.1, "success": False, "classifier_prob": -1.0,
            "reward_terms": {k: 0.0 for k in ("pose_progress", "depth_progress", "success", "force_penalty",
                                               "jerk_penalty", "outside", "protective_stop")},
            "authority": "policy", "phase": "descend", "proposal": [0.0] * 4, "projected": [0.0] * 4, "sent": [0.0] * 4}
    ticks = iter(range(10**9))
    out = {"view: projecting the marks": us(lambda: cell.view_marks(("front", "wrist"), view_px)),
           "view: state with the two images, less without": us(shown.to_bytes) - us(plain.to_bytes),
           "live: one step into the batched stream": us(lambda: view.step("a0", next(ticks), step), 2000)}
    view.close()
    return out


if __name__ == "__main__":
    main()
