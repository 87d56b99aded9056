"""Labeled camera frames for the success classifier (`hil reward collect`).

A `FrameSet` holds N samples of the two 64×64 cameras (front, wrist) and the robot's own
proprioception at the same step (`PROPRIO_FIELDS`: the TCP's height and the wrist wrench, as
the state vector has them), with the label source's verdict and the category each frame
falls in, judged from the simulator's true state (never seen by the classifier):

    success    the evaluator says inserted (label 1)
    reset      the first frame of an episode
    partial    the peg in the hole but 3 mm or more short of the success depth
    almost     in the hole, less than 3 mm short (looks like success; kept out of the challenge)
    near_miss  the peg at the fixture-top height, beside the hole
    free       anything else (moving, hovering, aligning)

The label policy (who labels, by what rule) is saved with the data.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import safetensors.numpy as stnp

from hil import ENV_ID
from hil.cell import NominalSkill
from hil.cell.layout import DEPTH, TCP_IN_FIXTURE, state_slice
from hil.cell.protocol import cell_of
from hil.codec import safetensors_metadata
from hil.config import HilConfig
from hil.policy import atomic_write_bytes
from hil.rewards.settings import CAMERA_SHIFT_MM, SHIFTED_EPISODES
from hil.seeds import seed_range

__all__ = ["CATEGORIES", "FrameSet", "frame_category", "collect_frames", "collect_training_frames", "camera_shift",
           "LABEL_POLICY", "CAMERAS", "SHIFTED_EPISODES", "CAMERA_SHIFT_MM", "PROPRIO_FIELDS", "proprio_of"]

CATEGORIES = ("success", "reset", "partial", "near_miss", "free", "almost")
CAMERAS = ("front", "wrist")
# What the classifier may read besides the frames: the robot's own measurements, never the
# fixture estimate or anything from the true hole pose. The TCP's height is world z (m) from the
# arm's kinematics; the wrench is tared at reset (N, N·m, tool frame).
PROPRIO_FIELDS = ("tcp_height_m", "force_x_n", "force_y_n", "force_z_n", "torque_x_nm", "torque_y_nm", "torque_z_nm")
_TCP_Z = state_slice("tcp_pos").start + 2
_WRENCH = state_slice("wrench")


def proprio_of(state: np.ndarray) -> np.ndarray:
    """(..., STATE_DIM) state vectors → (..., 7) float32 in `PROPRIO_FIELDS` order."""
    state = np.asarray(state, np.float32)
    return np.concatenate([state[..., _TCP_Z:_TCP_Z + 1], state[..., _WRENCH]], axis=-1)


LABEL_POLICY = ("labeler: hil.evaluator (independent of reward and policy), every control step; rule: success "
                "= peg tip ≥ evaluator.success_depth_m below the fixture top, inside the hole, yaw within "
                "tolerance; 2 held steps recorded after each success")


@dataclass(frozen=True)
class FrameSet:
    images: np.ndarray  # (N, 2, H, W, 3) uint8: front, wrist
    label: np.ndarray  # (N,) uint8, 1 = success
    category: np.ndarray  # (N,) uint8, index into CATEGORIES (or a challenge category list)
    episode: np.ndarray  # (N,) int64
    step: np.ndarray  # (N,) int64
    depth_m: np.ndarray  # (N,) float32, true tip height above the fixture top (negative = in the hole)
    label_policy: str = LABEL_POLICY
    categories: tuple[str, ...] = CATEGORIES
    collection: str = ""  # how the episodes were rolled out (slices, counts, camera randomization)
    proprio: np.ndarray | None = None  # (N, 7) float32 in PROPRIO_FIELDS order; None in sets collected before it

    _ROWS = ("images", "label", "category", "episode", "step", "depth_m", "proprio")

    def __len__(self) -> int:
        return int(self.label.shape[0])

    def subset(self, mask: np.ndarray) -> "FrameSet":
        return replace(self, **{k: getattr(self, k)[mask] for k in self._ROWS if getattr(self, k) is not None})

    def data_hash(self) -> str:
        h = hashlib.sha256()
        for a in (self.images, self.label, self.category, self.proprio):
            if a is not None:  # a set collected before proprioception hashes as it did
                h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()

    def save(self, path: Path) -> None:
        tensors = {k: np.ascontiguousarray(getattr(self, k)) for k in self._ROWS if getattr(self, k) is not None}
        meta = {"label_policy": self.label_policy, "categories": json.dumps(list(self.categories)),
                "data_hash": self.data_hash(), "collection": self.collection}
        atomic_write_bytes(Path(path), stnp.save(tensors, metadata=meta))

    @classmethod
    def load(cls, path: Path) -> "FrameSet":
        data = Path(path).read_bytes()
        t = stnp.load(data)
        meta = safetensors_metadata(data)
        return cls(t["images"], t["label"], t["category"], t["episode"], t["step"], t["depth_m"],
                   meta["label_policy"], tuple(json.loads(meta["categories"])), meta.get("collection", ""),
                   t.get("proprio"))

    @staticmethod
    def concat(sets: list["FrameSet"], renumber: bool = False) -> "FrameSet":
        """One set of all; `renumber`: each set's episodes after the previous sets' (the held-out
        split is by episode, so two collections' episode 1 must not become one episode)."""
        first = sets[0]
        if renumber:
            offset, moved = 0, []
            for fs in sets:
                moved.append(replace(fs, episode=fs.episode + offset))
                offset = int(moved[-1].episode.max(initial=offset)) + 1
            sets = moved
        rows = {k: np.concatenate([getattr(s, k) for s in sets])
                for k in FrameSet._ROWS if all(getattr(s, k) is not None for s in sets)}
        return replace(first, **{"proprio": None, **rows},
                       collection="; ".join(s.collection for s in sets if s.collection))


def frame_category(step: int, success: bool, true_state: np.ndarray, clearance: float, chamfer: float,
                   success_depth: float = 0.018) -> str:
    dx, dy, dz = (float(v) for v in true_state[TCP_IN_FIXTURE][:3])
    if success:
        return "success"
    if step == 0:
        return "reset"
    lateral = math.hypot(dx, dy)
    if dz < -0.002 and lateral < clearance / 2 + 0.001:
        return "almost" if dz < -(success_depth - 0.003) else "partial"
    if abs(dz) < 0.003 and lateral > clearance / 2 + chamfer / 2:
        return "near_miss"
    return "free"


def _camera_cfg(cfg: HilConfig, slice_name: str):
    return replace(cfg.cell, slice=slice_name, cameras=replace(cfg.cell.cameras, names=CAMERAS))


def collect_frames(cfg: HilConfig, slices: tuple[str, ...], episodes_per_slice: int, seed: int = 0,
                   noise: float = 0.05, every: int = 1, variant=None, progress=None) -> FrameSet:
    """Roll out the nominal skill (plus Gaussian action noise, std drawn per episode from
    [0, noise], so that it also fails) on each slice with both cameras; keep every `every`-th frame, all success frames
    and the first. `variant(env, rng, obs, step)`, when given, is applied after each reset and
    each step (`camera_shift`, the challenge's variants)."""
    rows: dict[str, list] = {k: [] for k in FrameSet._ROWS}
    rng = np.random.default_rng(seed)
    ep_id = 0
    for s_i, name in enumerate(slices):
        env = gym.make(ENV_ID, config=_camera_cfg(cfg, name), disable_env_checker=True)
        cell = cell_of(env)
        skill = NominalSkill(cfg.cell.action, cfg.cell.skill)
        for e in range(episodes_per_slice):
            ep_id += 1
            obs, info = env.reset(seed=seed_range("reward-frames").seed(s_i * 10_000 + e, seed))
            if variant is not None:
                obs = variant(env, rng, obs)
            skill.reset()
            std = noise * float(rng.uniform())
            clearance, chamfer = cell.params.clearance, cell.geometry.chamfer
            hold, t, success = 0, 0, False
            while True:
                keep = t == 0 or success or t % every == 0
                if keep:
                    true = cell.true_state()
                    rows["images"].append(np.stack([obs["front"], obs["wrist"]]))
                    rows["label"].append(int(success))
                    rows["category"].append(CATEGORIES.index(frame_category(t, success, true, clearance, chamfer,
                                                                             cfg.cell.evaluator.success_depth_m)))
                    rows["episode"].append(ep_id)
                    rows["step"].append(t)
                    rows["depth_m"].append(float(true[DEPTH]))
                    rows["proprio"].append(proprio_of(obs["state"]))
                if success:
                    hold += 1
                    if hold > 2:
                        break
                    action = np.zeros(4, np.float32)
                else:
                    action = np.clip(skill.act(obs["state"]) + rng.normal(0, std, 4), -1, 1).astype(np.float32)
                obs, _, terminated, truncated, info = env.step(action)
                obs = variant(env, rng, obs, step=True) if variant is not None else obs
                t += 1
                success = bool(info["is_success"])
                if (terminated and not success) or truncated:
                    break
            if progress:
                progress(ep_id, len(slices) * episodes_per_slice)
        env.close()
    return FrameSet(np.stack(rows["images"]), np.array(rows["label"], np.uint8), np.array(rows["category"], np.uint8),
                    np.array(rows["episode"], np.int64), np.array(rows["step"], np.int64),
                    np.array(rows["depth_m"], np.float32), proprio=np.stack(rows["proprio"]).astype(np.float32))


def camera_shift(max_m: float):
    """A `collect_frames` variant: at each reset both cameras move from their mounts by
    U(±max_m) on each axis, drawn per camera, and the reset's frames are taken again."""
    def variant(env, rng, obs, step=False):
        if not step:
            cell = cell_of(env)
            cell.shift_cameras(rng.uniform(-max_m, max_m, (cell.n_cameras, 3)))
            obs = {**obs, **cell.recapture()}
        return obs
    return variant


def collect_training_frames(cfg: HilConfig, slices: tuple[str, ...], episodes: int, seed: int = 0,
                            shifted_episodes: int = SHIFTED_EPISODES, camera_shift_mm: float = CAMERA_SHIFT_MM,
                            progress=None, shifted_progress=None) -> FrameSet:
    """`hil reward collect`'s frames: `episodes` a slice with the cameras on their mounts (collection
    seed `seed`), then `shifted_episodes` a slice with both cameras moved by U(±camera_shift_mm) on
    each axis, drawn per episode (seed + 1), so that the classifier learns insertion rather than
    where things sit in the frame. The FrameSet's `collection` says all of it."""
    data = collect_frames(cfg, slices, episodes, seed=seed, progress=progress)
    data = replace(data, collection=f"{episodes} episodes a slice on {','.join(slices)}, collection seed {seed}, "
                                    f"cameras on their mounts")
    if shifted_episodes <= 0 or camera_shift_mm <= 0:
        return data
    shifted = collect_frames(cfg, slices, shifted_episodes, seed=seed + 1, progress=shifted_progress,
                             variant=camera_shift(camera_shift_mm / 1000))
    shifted = replace(shifted, collection=f"{shifted_episodes} episodes a slice on {','.join(slices)}, collection "
                                          f"seed {seed + 1}, both cameras moved by U(±{camera_shift_mm:g} mm) per "
                                          f"axis per episode")
    return FrameSet.concat([data, shifted], renumber=True)
