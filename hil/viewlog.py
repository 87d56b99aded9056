"""What a block looks like in rerun: one set of entity paths, written by one set of functions,
whether the stream is live (`hil block run --viz live`, `hil operator --viz live`) or replayed
from the block's records afterwards (`--viz PATH.rrd|spawn`, `hil.budgets.viz`). Because both
call the same `ViewLog` methods with the same record dicts, a saved `.rrd` and a live view hold
the same entities (tests/test_viewlog.py checks it over a real rerun sink).

Entities, per actor `<a>` (timeline `step`: the actor's steps over all its episodes):

    <a>/camera/<name>                 Image, when frames exist (the cell's, or the supervisor's view)
    <a>/tcp                           Points3D: the tool point after the step (m)
    <a>/trajectory/ep<NNNNN>          LineStrips3D: the episode's TCP path (green success, red not)
    <a>/force_n                       Scalars: wrist force (N)
    <a>/reward/total, <a>/reward/<term>   Scalars: the shaped reward and each logged term
    <a>/evaluator_success             Scalars: the independent evaluator (0/1)
    <a>/classifier_prob               Scalars: the learned classifier, when it runs
    <a>/authority                     Scalars: 0 policy, 1 operator, 1.5 hold, 2 E-stop
    <a>/phase                         Scalars: the skill's phase index (hil.residual.PHASES)
    <a>/action/proposal|projected|sent    Scalars (4,): normalized x, y, z, yaw

and for the block (timeline `time`: wall clock):

    learner/loss/critic, learner/loss/actor, learner/alpha   Scalars
    learner/utd_achieved, learner/checkpoint_version         Scalars
    budget/<meter>                    Scalars: fraction of the meter's limit left (1 → 0)
"""

from __future__ import annotations

import logging
import os
import socket
import sys
import time
from pathlib import Path
from collections.abc import Callable, Iterable
from urllib.parse import urlparse

import numpy as np

__all__ = ["ViewLog", "AUTHORITY_LEVEL", "is_live", "live_address", "live_viewer", "viewer_reachable"]

log = logging.getLogger("hil.viz")
AUTHORITY_LEVEL = {"policy": 0.0, "operator": 1.0, "hold": 1.5, "estop": 2.0}
_PROBE_EVERY_S = 5.0  # a live viewer that went away is noticed within this
_BATCH_STEPS, _BATCH_S = 128, 0.5  # step rows go out in batches of this many, or this old
_REWARD_TERMS_SKIPPED = ("total",)  # the step's own reward is reward/total


def is_live(option: str | None) -> bool:
    """Whether a --viz value asks for the live view ("live" or "live=URL")."""
    return bool(option) and option.split("=", 1)[0] == "live"


def live_address(url: str) -> tuple[str, int]:
    """(host, port) of a rerun gRPC url such as rerun+http://127.0.0.1:9876/proxy."""
    parsed = urlparse(url.removeprefix("rerun+"))
    if parsed.scheme not in ("http", "https") or not parsed.hostname or parsed.port is None:
        raise ValueError(f"not a rerun viewer address (rerun+http://HOST:PORT/proxy): {url!r}")
    return parsed.hostname, parsed.port


def viewer_reachable(url: str, timeout_s: float = 1.0) -> bool:
    try:
        with socket.create_connection(live_address(url), timeout=timeout_s):
            return True
    except OSError:
        return False


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def live_viewer(option: str, echo: Callable[[str], None] = print, wait_s: float = 8.0) -> str:
    """The viewer address for `--viz live[=URL]`, or "" (with the reason echoed) when none can be
    reached."""
    _, _, url = option.partition("=")
    if url:
        try:
            live_address(url)
        except ValueError as exc:
            echo(f"live view off: {exc}")
            return ""
        if not viewer_reachable(url):
            echo(f"live view off: no rerun viewer at {url}; the block goes on without it")
            return ""
        echo(f"live view: streaming to the rerun viewer at {url}")
        return url
    os.environ.setdefault("RUST_LOG", "off")
    import rerun as rr

    port = _free_port()
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    beside = Path(sys.executable).with_name("rerun")  # the venv's viewer, when its bin/ is not on PATH
    try:  # a stream of its own only to start the viewer: the block's processes connect to it
        rr.spawn(port=port, connect=False, hide_welcome_screen=True, recording=rr.RecordingStream("hil-viewer"),
                 executable_path=str(beside) if beside.is_file() else None)
    except Exception as exc:  # noqa: BLE001 - no viewer binary, or it cannot start
        first = next((line for line in str(exc).splitlines() if line.strip()), "")
        echo(f"live view off: the rerun viewer did not start ({type(exc).__name__}: {first}); the block goes on")
        return ""
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        if viewer_reachable(url, 0.5):
            echo(f"live view: a rerun viewer spawned at {url}")
            return url
        time.sleep(0.2)
    echo(f"live view off: the spawned rerun viewer is not listening at {url} after {wait_s:.0f} s "
         "(no display? give --viz live=URL of a running viewer); the block goes on without it")
    return ""


class ViewLog:
    """One rerun recording stream. `live` streams to a viewer (None, with one warning line, when
    it cannot be reached); `to_file` writes an .rrd; `spawn` opens a viewer. The live stream is
    probed every few seconds: a viewer that goes away costs one warning line, then nothing."""

    def __init__(self, stream, where: str, live_url: str = "", who: str = "") -> None:
        self.stream, self.where, self.live_url, self.who = stream, where, live_url, who
        self.enabled = True
        self._probed = time.monotonic()
        self._pending: dict[str, list[tuple[int, dict]]] = {}  # actor → [(tick, step record)]
        self._count, self._flushed = 0, time.monotonic()

    # -- opening ------------------------------------------------------------------------------
    @staticmethod
    def _new(recording_id: str):
        # rerun's own (Rust) log lines would repeat a lost viewer on every write: this class says
        # it once. Read when rerun first loads; a RUST_LOG of the user's own is kept.
        os.environ.setdefault("RUST_LOG", "off")
        import rerun as rr

        return rr.RecordingStream("hil", recording_id=recording_id)

    @classmethod
    def live(cls, url: str, recording_id: str, who: str) -> "ViewLog | None":
        try:
            reachable = viewer_reachable(url)
        except ValueError as exc:
            log.warning("%s: live view off: %s", who, exc)
            return None
        if not reachable:
            log.warning("%s: no rerun viewer at %s: live view off, the block goes on without it", who, url)
            return None
        stream = cls._new(recording_id)
        stream.connect_grpc(url)
        return cls(stream, url, url, who)

    @classmethod
    def to_file(cls, path: str, recording_id: str) -> "ViewLog":
        stream = cls._new(recording_id)
        stream.save(path)
        return cls(stream, path)

    @classmethod
    def spawn(cls, recording_id: str) -> "ViewLog":
        stream = cls._new(recording_id)
        stream.spawn()
        return cls(stream, "a spawned rerun viewer")

    def _alive(self) -> bool:
        if not self.enabled:
            return False
        if self.live_url and time.monotonic() - self._probed > _PROBE_EVERY_S:
            self._probed = time.monotonic()
            if not viewer_reachable(self.live_url):
                log.warning("%s: the rerun viewer at %s went away: live view off, the block goes on",
                            self.who, self.live_url)
                self.close()
                return False
        return True

    def close(self) -> None:
        if self.enabled:
            try:
                self.flush_steps()
            except RuntimeError:
                pass
            self.enabled = False
            try:
                self.stream.flush(timeout_sec=5.0)
            except RuntimeError:  # the viewer is gone ("gRPC connection severed"): nothing to flush to
                pass
            try:
                self.stream.disconnect()
            except RuntimeError:
                pass

    # -- per actor ------------------------------------------------------------------------------
    def step(self, actor: str, tick: int, step: dict) -> None:
        """One step record (`hil.records.StepRecord`'s fields as a dict, not changed afterwards)
        at the actor's tick. Steps are buffered and sent as columns, one call per entity per
        batch (a few µs a step against ~600 µs for one call per entity per step): every
        `_BATCH_STEPS` steps, after `_BATCH_S`, at the episode's end and at `close`."""
        if not self._alive():
            return
        self._pending.setdefault(actor, []).append((tick, step))
        self._count += 1
        if self._count >= _BATCH_STEPS or time.monotonic() - self._flushed > _BATCH_S:
            self.flush_steps()

    def flush_steps(self) -> None:
        """Send every buffered step, one column batch per entity."""
        import rerun as rr

        from hil.residual import phase_index

        pending, self._pending, self._count, self._flushed = self._pending, {}, 0, time.monotonic()
        if not self.enabled:
            return
        send = self.stream.send_columns
        for actor, rows in pending.items():
            ticks = [t for t, _ in rows]
            steps = [s for _, s in rows]
            index = [rr.TimeColumn("step", sequence=ticks)]

            def scalars(name: str, values, idx=index) -> None:
                send(f"{actor}/{name}", indexes=idx, columns=rr.Scalars.columns(scalars=np.asarray(values, np.float64)))

            positions = np.asarray([s["next_obs"][:3] for s in steps], np.float32)
            send(f"{actor}/tcp", indexes=index,
                 columns=rr.Points3D.columns(positions=positions).partition([1] * len(ticks)))
            scalars("force_n", [s["force_n"] for s in steps])
            scalars("reward/total", [s["reward"] for s in steps])
            terms = [k for k, v in (steps[0].get("reward_terms") or {}).items()
                     if k not in _REWARD_TERMS_SKIPPED and isinstance(v, (int, float))]
            for term in terms:
                scalars(f"reward/{term}", [float(s["reward_terms"][term]) for s in steps])
            scalars("evaluator_success", [float(s["success"]) for s in steps])
            judged = [(t, s["classifier_prob"]) for t, s in rows if s.get("classifier_prob", -1.0) >= 0]
            if judged:
                scalars("classifier_prob", [p for _, p in judged], [rr.TimeColumn("step", sequence=[t for t, _ in judged])])
            scalars("authority", [AUTHORITY_LEVEL.get(s.get("authority", "policy"), 0.0) for s in steps])
            scalars("phase", [float(phase_index(s["phase"])) for s in steps])
            for name in ("proposal", "projected", "sent"):
                flat = np.asarray([s[name] for s in steps], np.float64)
                send(f"{actor}/action/{name}", indexes=index,
                     columns=rr.Scalars.columns(scalars=flat.reshape(-1)).partition([flat.shape[1]] * len(ticks)))

    def frames(self, actor: str, tick: int, frames: dict[str, np.ndarray]) -> None:
        import rerun as rr

        if not frames or not self._alive():
            return
        self.stream.set_time("step", sequence=tick)
        for name, image in frames.items():
            self.stream.log(f"{actor}/camera/{name}", rr.Image(image))

    def episode(self, actor: str, tick: int, episode: int, tcp_path: Iterable, success: bool) -> None:
        import rerun as rr

        pts = np.asarray(list(tcp_path), np.float32).reshape(-1, 3)
        if len(pts) == 0 or not self._alive():
            return
        self.flush_steps()
        self.stream.set_time("step", sequence=tick)
        color = (40, 180, 60) if success else (200, 60, 40)
        self.stream.log(f"{actor}/trajectory/ep{episode:05d}", rr.LineStrips3D([pts], colors=[color]))

    def operator_state(self, state) -> None:
        """What an operator sees (`hil.messages.ActorState`), on the `time` timeline: the same
        actor entities, from the operator's side (`hil operator --viz live`)."""
        import rerun as rr

        from hil.residual import phase_index

        if state.step < 0 or not self._alive():
            return
        s, a = self.stream, state.actor
        s.set_time("time", timestamp=state.stamp)
        for name, image in state.images.items():
            s.log(f"{a}/camera/{name}", rr.Image(image))
        s.log(f"{a}/force_n", rr.Scalars(state.force_n))
        s.log(f"{a}/authority", rr.Scalars(AUTHORITY_LEVEL.get("estop" if state.estop else state.authority, 0.0)))
        s.log(f"{a}/phase", rr.Scalars(float(phase_index(state.phase))))

    # -- the block ------------------------------------------------------------------------------
    def learner(self, row: dict) -> None:
        """One row of learner/metrics.jsonl (`hil.learner.service`)."""
        import rerun as rr

        if not self._alive():
            return
        s = self.stream
        s.set_time("time", timestamp=row["stamp"])
        for key, path in (("critic_loss", "loss/critic"), ("actor_loss", "loss/actor"), ("alpha", "alpha"),
                          ("utd_achieved", "utd_achieved"), ("version", "checkpoint_version")):
            if isinstance(row.get(key), (int, float)):
                s.log(f"learner/{path}", rr.Scalars(float(row[key])))

    def budget(self, row: dict) -> None:
        """One row of keeper/burn.jsonl (`hil.budgets.keeper`): each meter's fraction left."""
        import rerun as rr

        if not self._alive():
            return
        self.stream.set_time("time", timestamp=row["stamp"])
        for meter, left in row["left"].items():
            self.stream.log(f"budget/{meter}", rr.Scalars(float(left)))

    def text(self, path: str, markdown: str) -> None:
        import rerun as rr

        if self._alive():
            self.stream.log(path, rr.TextDocument(markdown, media_type="text/markdown"), static=True)
