"""A block's demos and interventions as a LeRobotDataset (format v3.0), for LeRobot users.

    OUT/meta/info.json                          codebase_version "v3.0", fps, features, totals
    OUT/meta/tasks.parquet                      one row per task (index: the task's text)
    OUT/meta/episodes/chunk-000/file-000.parquet  one row per episode: length, task, where its frames are
    OUT/meta/stats.json                         min, max, mean, std, count of every numeric feature
    OUT/data/chunk-000/file-000.parquet         one row per frame

Episodes: every demo episode of the block (task "demonstration"), then every stretch of
consecutive intervened steps of a training episode (task "intervention": the person's
correction, the part a policy should copy). Frames, one per control step at the cell's
control rate: `observation.state` (the state the policy saw, float32), `action` (the action
sent to the cell after the safety projection, normalized to [-1, 1]), `next.reward`,
`next.done` (the episode ended here), `next.success` (the evaluator's verdict) and
`complementary_info.is_intervention`; with the block's camera frames (every step recorded)
also `observation.images.<camera>` as PNG images: the frames each step acted on, beside its
state. Written with pyarrow; read back by the `lerobot-dataset` package's `LeRobotDataset` in
the tests.
"""

from __future__ import annotations

import bisect
import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["export_lerobot", "LeRobotExport", "CODEBASE_VERSION"]

CODEBASE_VERSION = "v3.0"
_DATA = "data/chunk-000/file-000.parquet"
_EPISODES = "meta/episodes/chunk-000/file-000.parquet"
TASKS = {"demo": "demonstration: insert the peg (nominal skill)", "intervention": "intervention: the supervisor's correction"}


@dataclass(frozen=True)
class LeRobotExport:
    out: Path
    episodes: int
    frames: int
    demo_episodes: int
    intervention_episodes: int
    cameras: tuple[str, ...]


def _episodes_of(run_dir: Path):
    """(kind, steps, frames by cell time) for each exported episode, demos first."""
    from hil.records import read_frames as frames_of
    from hil.records import read_topics

    for f in sorted((run_dir / "demos").glob("*.mcap")):
        topics = read_topics(f)
        if topics.get("/hil/step"):
            yield "demo", topics["/hil/step"], frames_of(topics)
    for f in sorted(run_dir.glob("actors/*/episodes/*.mcap")):
        topics = read_topics(f)
        steps = topics.get("/hil/step", [])
        run: list[dict] = []
        for s in [*steps, None]:  # a stretch of intervened steps is one episode
            if s is not None and s["intervened"]:
                run.append(s)
            elif run:
                yield "intervention", run, frames_of(topics)
                run = []


def _png(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def _stats(values: np.ndarray) -> dict:
    v = values.reshape(len(values), -1).astype(np.float64)
    return {"min": v.min(0).tolist(), "max": v.max(0).tolist(), "mean": v.mean(0).tolist(), "std": v.std(0).tolist(),
            "count": [len(v)]}


def _image_stats(images: list[np.ndarray]) -> dict:
    px = np.stack(images).astype(np.float64) / 255.0  # (N, H, W, 3) → per channel, as (3, 1, 1)
    per = lambda f: [[[float(c)]] for c in f(px, axis=(0, 1, 2))]  # noqa: E731
    return {"min": per(np.min), "max": per(np.max), "mean": per(np.mean), "std": per(np.std), "count": [len(images)]}


def _observed_frames(step: dict, frames: dict[int, dict]) -> dict:
    """The frames the step acted on: the newest recorded before the step's end (its previous
    step's, or the reset's at time 0), as LeRobot pairs `observation.images.*` with
    `observation.state`; {} when none was recorded."""
    end_ns = step["cell_time_s"] * 1e9 - 1e6  # frames lie on whole control periods: 1 ms clears rounding
    times = sorted(frames)
    i = bisect.bisect_right(times, end_ns)
    return frames[times[i - 1]] if i else {}


def _columns(episodes: list, cams: list[str], fps: int, progress=None):
    """Every step as a row of the data file's columns; the cameras' frames by camera; the episodes' rows."""
    cols: dict[str, list] = {k: [] for k in ("observation.state", "action", "next.reward", "next.done", "next.success",
                                            "complementary_info.is_intervention", "timestamp", "frame_index",
                                            "episode_index", "index", "task_index")}
    images: dict[str, list] = {c: [] for c in cams}
    rows = []
    task_index = {kind: i for i, kind in enumerate(TASKS)}
    index = 0
    for e, (kind, steps, frames) in enumerate(episodes):
        start = index
        for j, s in enumerate(steps):
            cols["observation.state"].append(np.asarray(s["obs"], np.float32))
            cols["action"].append(np.asarray(s["sent"], np.float32))
            cols["next.reward"].append(float(s["reward"]))
            cols["next.done"].append(bool(s["terminated"] or s["truncated"]))
            cols["next.success"].append(bool(s["success"]))
            cols["complementary_info.is_intervention"].append(kind == "intervention")
            cols["timestamp"].append(j / fps)
            cols["frame_index"].append(j)
            cols["episode_index"].append(e)
            cols["index"].append(index)
            cols["task_index"].append(task_index[kind])
            seen = _observed_frames(s, frames)
            for c in cams:
                images[c].append(seen[c])
            index += 1
        rows.append({"episode_index": e, "tasks": [TASKS[kind]], "length": index - start, "data/chunk_index": 0,
                     "data/file_index": 0, "dataset_from_index": start, "dataset_to_index": index,
                     "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
        if progress:
            progress(e + 1, len(episodes))
    return cols, images, rows


def _write_data(path: Path, cols: dict, images: dict) -> None:
    """data/chunk-000/file-000.parquet: fixed-size float lists, scalars, and PNG-encoded images."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    state_dim, act_dim = len(cols["observation.state"][0]), len(cols["action"][0])
    f32 = pa.float32()
    arrays = {
        "observation.state": pa.array([v.tolist() for v in cols["observation.state"]], pa.list_(f32, state_dim)),
        "action": pa.array([v.tolist() for v in cols["action"]], pa.list_(f32, act_dim)),
        "next.reward": pa.array(cols["next.reward"], f32), "next.done": pa.array(cols["next.done"], pa.bool_()),
        "next.success": pa.array(cols["next.success"], pa.bool_()),
        "complementary_info.is_intervention": pa.array(cols["complementary_info.is_intervention"], pa.bool_()),
        "timestamp": pa.array(cols["timestamp"], f32),
        **{k: pa.array(cols[k], pa.int64()) for k in ("frame_index", "episode_index", "index", "task_index")},
    }
    image_type = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    for c, frames in images.items():
        arrays[f"observation.images.{c}"] = pa.array([{"bytes": _png(img), "path": None} for img in frames],
                                                     image_type)
    path.parent.mkdir(parents=True)
    pq.write_table(pa.table(arrays), path)


def _info(cols: dict, images: dict, episodes: int, frames: int, fps: int, state_names: list[str] | None) -> dict:
    """meta/info.json: the format's version, totals, paths and every feature's dtype and shape."""
    scalar = lambda dtype: {"dtype": dtype, "shape": [1], "names": None}  # noqa: E731
    act_dim = len(cols["action"][0])
    features = {
        "observation.state": {"dtype": "float32", "shape": [len(cols["observation.state"][0])],
                              "names": state_names or None},
        "action": {"dtype": "float32", "shape": [act_dim],
                   "names": ["dx", "dy", "dz", "dyaw"] if act_dim == 4 else None},
        "next.reward": scalar("float32"), "next.done": scalar("bool"), "next.success": scalar("bool"),
        "complementary_info.is_intervention": scalar("bool"),
        **{f"observation.images.{c}": {"dtype": "image", "shape": list(fr[0].shape),
                                      "names": ["height", "width", "channels"]} for c, fr in images.items()},
        "timestamp": scalar("float32"), **{k: scalar("int64") for k in ("frame_index", "episode_index", "index",
                                                                          "task_index")},
    }
    return {"codebase_version": CODEBASE_VERSION, "robot_type": "hil-insertion-cell", "total_episodes": episodes,
            "total_frames": frames, "total_tasks": len(TASKS), "chunks_size": 1000, "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200, "fps": int(fps), "splits": {"train": f"0:{episodes}"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet", "video_path": None,
            "features": features}


def export_lerobot(run_dir: Path, out: Path, fps: int, state_names: list[str] | None = None,
                   progress=None) -> LeRobotExport:
    """Write the LeRobotDataset; `out` must not exist yet (nothing is overwritten)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    run_dir, out = Path(run_dir), Path(out)
    if out.exists():
        raise ValueError(f"{out} exists: choose a new folder (an export never overwrites)")
    episodes = list(_episodes_of(run_dir))
    if not episodes:
        raise ValueError(f"{run_dir}: no demo episodes (demos/*.mcap) and no intervened steps to export")
    cams = sorted(set.intersection(*[set(_observed_frames(s, fr)) for _, steps, fr in episodes for s in steps]))
    cols, images, rows = _columns(episodes, cams, fps, progress)
    _write_data(out / _DATA, cols, images)
    (out / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(rows), out / _EPISODES)
    _write_tasks(out / "meta" / "tasks.parquet")
    frames = len(cols["index"])
    info = _info(cols, images, len(rows), frames, fps, state_names)
    (out / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    stats = {k: _stats(np.asarray(cols[k], np.float64)) for k in cols}
    stats.update({f"observation.images.{c}": _image_stats(images[c]) for c in cams})
    (out / "meta" / "stats.json").write_text(json.dumps(stats, indent=1))
    kinds = [k for k, _, _ in episodes]
    return LeRobotExport(out, len(rows), frames, kinds.count("demo"), kinds.count("intervention"), tuple(cams))


def _write_tasks(path: Path) -> None:
    """meta/tasks.parquet as pandas writes it: a `task_index` column indexed by the task's text
    (LeRobot reads it with pandas and looks tasks up by that index)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table({"task_index": pa.array(range(len(TASKS)), pa.int64()), "task": pa.array(list(TASKS.values()))})
    pandas_meta = {"index_columns": ["task"], "column_indexes": [],
                   "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                                "numpy_type": "int64", "metadata": None},
                               {"name": "task", "field_name": "task", "pandas_type": "unicode",
                                "numpy_type": "object", "metadata": None}],
                   "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.0"}
    pq.write_table(table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()}), path)
