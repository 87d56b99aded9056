"""Raw trial records: one MCAP file per episode, JSON messages with JSON schemas.

Topics: `/hil/step` (a `StepRecord` per control step) and `/hil/episode` (an
`EpisodeRecord` when the episode closes). Third-party readers (Foxglove,
`rerun mcap`) open them. Chunks are small, so a killed writer loses at most the
last moments; `read_episode` recovers every complete message of a truncated file.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import orjson
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader
from mcap.writer import CompressionType, Writer

from hil.events import AuthorityEvent, ControlEvent, HumanCharge, ResetEvent, ResetRecord, RewardEvent

__all__ = ["StepRecord", "EpisodeRecord", "EpisodeWriter", "plain", "read_episode", "read_frames", "read_topics", "count_mcap_steps", "STEP_TOPIC",
           "EPISODE_TOPIC", "AUTHORITY_TOPIC", "CHARGE_TOPIC", "REWARD_EVENT_TOPIC",
           "RESET_EVENT_TOPIC", "RESET_TOPIC", "CONTROL_TOPIC", "CAMERA_TOPIC"]

STEP_TOPIC = "/hil/step"
EPISODE_TOPIC = "/hil/episode"
AUTHORITY_TOPIC = "/hil/authority"  # hil.events.AuthorityEvent
CHARGE_TOPIC = "/hil/charge"  # hil.events.HumanCharge
REWARD_EVENT_TOPIC = "/hil/reward_event"  # hil.events.RewardEvent
RESET_EVENT_TOPIC = "/hil/reset_event"  # hil.events.ResetEvent: every transition of the reset FSM
RESET_TOPIC = "/hil/reset"  # hil.events.ResetRecord: one per reset (the ledger's rows)
CONTROL_TOPIC = "/hil/control_event"  # hil.events.ControlEvent: gain fallbacks, schedule switches, probes
CAMERA_TOPIC = "/hil/camera"  # foxglove.RawImage JSON: the cameras' frames, when the cell has cameras


@dataclass(frozen=True)
class StepRecord:
    """One control step as the actor lived it. Actions are normalized (4,) lists."""

    actor: str
    episode: int
    step: int
    cell_time_s: float  # step × control period: what a real cell would have spent
    obs: list[float]  # the env state before the step
    next_obs: list[float]  # the env state after it
    policy_action: list[float]  # what the policy output (δa in residual mode)
    base_action: list[float]  # nominal/BC action under the residual (zeros otherwise)
    proposal: list[float]  # composed proposal given to Π_C
    projected: list[float]  # Π_C output
    sent: list[float]  # what the controller received
    projection_delta: list[float]
    projection_flags: list[str]
    phase: str
    intervened: bool  # the operator's action was sent this step
    authority: str  # "policy" | "operator" | "estop": who commanded this step
    reward: float
    reward_terms: dict[str, float]
    success: bool  # the evaluator's verdict after the step
    terminated: bool
    truncated: bool
    verdict_reason: str
    force_n: float
    checkpoint_version: int
    classifier_prob: float = -1.0  # the success classifier's probability (-1: no classifier)
    reward_version: str = ""
    action_age_s: float = 0.0  # observation → send on the actor's clock, less simulated-cell pauses (s)
    queue_delay_s: float = 0.0  # command ready → send (s); an operator's: since it was sent
    chunk_age_steps: int = -1  # an ACT base: steps since the oldest acting chunk's observation (-1: no chunk)
    chunk_latency_s: float = 0.0  # an ACT base: this step's chunk inference (s; 0 = no re-plan)
    learner_terminal: bool = False  # a sparse block: the classifier's first success, the learner's episode end
    after_learner_end: bool = False  # a sparse block: after it (in the cell's episode, not sent to the learner)


@dataclass(frozen=True)
class EpisodeRecord:
    actor: str
    episode: int
    seed: int | None
    slice: str
    steps: int
    success: bool
    verdict_reason: str
    return_: float
    checkpoint_versions: list[int]
    params: dict[str, Any]
    takeovers: int = 0
    intervention_steps: int = 0
    estop_steps: int = 0
    reward_version: str = ""
    reset_state: str = ""  # the reset the episode ended in
    quarantined: bool = False  # its transitions were kept out of replay


def _schema(cls: type) -> bytes:
    props = {f.name: {} for f in dataclasses.fields(cls)}
    return json.dumps({"title": f"hil.{cls.__name__}", "type": "object", "properties": props}).encode()


def plain(record: Any) -> dict[str, Any]:
    """A dataclass record as a dict for JSON, copying nothing: the records hold plain values
    (lists, dicts, numbers, strings), and `dataclasses.asdict` deep-copies every float of every
    list — a fifth of an evaluation episode's time, measured. A nested dataclass is converted."""
    out = {}
    for f in dataclasses.fields(record):
        value = getattr(record, f.name)
        out[f.name] = plain(value) if dataclasses.is_dataclass(value) and not isinstance(value, type) else value
    return out


class EpisodeWriter:
    """Writes one episode's MCAP file; `close` appends the episode record and the index.

    The file is created exclusively (a record is never overwritten: FileExistsError). What
    was written reaches the disk at least every `flush_every_s` of wall-clock (the open chunk
    is closed and the file flushed), so a SIGKILL loses at most about that much; `read_topics`
    reads a cut file up to its last complete chunk."""

    def __init__(self, path: Path, chunk_size: int = 32 * 1024, flush_every_s: float = 1.0) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "xb")
        self._flush_every_s = flush_every_s
        self._w = Writer(self._f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile="", library="hil")
        step_schema = self._w.register_schema("hil.StepRecord", "jsonschema", _schema(StepRecord))
        ep_schema = self._w.register_schema("hil.EpisodeRecord", "jsonschema", _schema(EpisodeRecord))
        self._step_ch = self._w.register_channel(STEP_TOPIC, "json", step_schema)
        self._ep_ch = self._w.register_channel(EPISODE_TOPIC, "json", ep_schema)
        self._event_ch = {
            cls: self._w.register_channel(topic, "json", self._w.register_schema(f"hil.{cls.__name__}", "jsonschema",
                                                                                  _schema(cls)))
            for cls, topic in ((AuthorityEvent, AUTHORITY_TOPIC), (HumanCharge, CHARGE_TOPIC),
                               (RewardEvent, REWARD_EVENT_TOPIC), (ResetEvent, RESET_EVENT_TOPIC),
                               (ResetRecord, RESET_TOPIC), (ControlEvent, CONTROL_TOPIC))
        }
        self._seq = 0
        self._camera_ch: int | None = None
        self.closed = False
        self._f.flush()  # the header and schemas: a file killed at once is still an MCAP file
        self._flushed_at = time.monotonic()

    def _add(self, channel: int, record: Any, t_ns: int) -> None:
        self._seq += 1
        try:
            data = json.dumps(plain(record)).encode()
        except TypeError:  # a dataclass nested in a list or dict: the deep conversion
            data = json.dumps(dataclasses.asdict(record)).encode()
        self._w.add_message(channel, log_time=t_ns, data=data, publish_time=t_ns, sequence=self._seq)

    def write_step(self, record: StepRecord) -> None:
        self._add(self._step_ch, record, int(record.cell_time_s * 1e9))
        if time.monotonic() - self._flushed_at >= self._flush_every_s:
            self.flush()

    def flush(self) -> None:
        """Close the open chunk (mcap 1.6 has no public call for it) and flush the file."""
        finalize = getattr(self._w, "_Writer__finalize_chunk", None)
        if finalize is not None:
            finalize()
        self._f.flush()
        self._flushed_at = time.monotonic()

    def write_frame(self, camera: str, image, t_ns: int) -> None:
        """One camera frame (H, W, 3) uint8 as a foxglove.RawImage (Foxglove and rerun show it)."""
        if self._camera_ch is None:
            schema = self._w.register_schema("foxglove.RawImage", "jsonschema", json.dumps({
                "title": "foxglove.RawImage", "type": "object",
                "properties": {k: {} for k in ("timestamp", "frame_id", "width", "height", "encoding", "step",
                                               "data")}}).encode())
            self._camera_ch = self._w.register_channel(CAMERA_TOPIC, "json", schema)
        h, w = image.shape[:2]
        msg = {"timestamp": {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}, "frame_id": camera,
               "width": w, "height": h, "encoding": "rgb8", "step": 3 * w,
               "data": base64.b64encode(image.tobytes()).decode()}
        self._seq += 1
        self._w.add_message(self._camera_ch, log_time=t_ns, data=json.dumps(msg).encode(), publish_time=t_ns,
                            sequence=self._seq)

    def write_event(self, record: Any, t_ns: int) -> None:
        """An AuthorityEvent or HumanCharge, at cell time t_ns."""
        self._add(self._event_ch[type(record)], record, t_ns)

    def close(self, summary: EpisodeRecord | None = None, t_ns: int = 0) -> None:
        if self.closed:
            return
        if summary is not None:
            self._add(self._ep_ch, summary, t_ns)
        self._w.finish()
        self._f.flush()
        self._f.close()
        self.closed = True


def _decode(data: bytes) -> Any:
    """One message's JSON: orjson (the report reads every evaluation step: stdlib json was half of
    its time), and the stdlib where orjson refuses what Python's json.dumps writes (NaN, Infinity)."""
    try:
        return orjson.loads(data)
    except orjson.JSONDecodeError:
        return json.loads(data)


def read_topics(path: Path) -> dict[str, list[dict[str, Any]]]:
    """topic → messages in file order; a truncated file yields every complete message before the cut."""
    out: dict[str, list[dict[str, Any]]] = {}
    with open(path, "rb") as f:
        reader = NonSeekingReader(f, validate_crcs=True)
        try:
            for _, channel, message in reader.iter_messages(log_time_order=False):
                out.setdefault(channel.topic, []).append(_decode(message.data))
        except (McapError, EOFError, ValueError):
            pass  # truncated: keep every complete message before the cut
    return out


def read_frames(topics: dict[str, list]) -> dict[int, dict]:
    """A file's camera frames by log time (ns): {t_ns: {camera: (H, W, 3) uint8}} (`read_topics`)."""
    import numpy as np

    out: dict = {}
    for msg in topics.get(CAMERA_TOPIC, []):
        t = int(msg["timestamp"]["sec"]) * 1_000_000_000 + int(msg["timestamp"]["nsec"])
        img = np.frombuffer(base64.b64decode(msg["data"]), np.uint8).reshape(msg["height"], msg["width"], 3)
        out.setdefault(t, {})[msg["frame_id"]] = img
    return out


def read_episode(path: Path) -> tuple[list[dict[str, Any]], dict[str, Any] | None]:
    """All step messages (in file order) and the episode record (None if the file was cut short)."""
    topics = read_topics(path)
    episodes = topics.get(EPISODE_TOPIC, [])
    return topics.get(STEP_TOPIC, []), (episodes[-1] if episodes else None)


def count_mcap_steps(folder: Path) -> tuple[int, int, int]:
    """(steps, episodes, closed episodes) over every MCAP file below folder."""
    steps = episodes = closed = 0
    for f in sorted(Path(folder).rglob("*.mcap")):
        s, summary = read_episode(f)
        steps += len(s)
        episodes += 1
        closed += summary is not None
    return steps, episodes, closed
