"""Replay for RLPD: a demo buffer (demos and interventions) and an online buffer.

Batches mix both at `demo_ratio` (RLPD's symmetric sampling, 0.5). Intervened
transitions go to both buffers (HIL-SERL). Transitions are de-duplicated by
(actor, episode, step), persisted as append-only safetensors segments, and
reloaded on restart, so nothing an actor sent is lost or counted twice.

With `n_step` > 1 a sampled transition's reward becomes the discounted sum of up to n
rewards along its own episode, and `discount` (γ^k, k ≤ n) the factor on the bootstrap.
The walk follows the stored (source, episode, step) keys, so it stops at an episode's
end, at a gap (a batch from another actor stored in between) or at a terminal step; it
never joins two episodes. The returns are uncorrected for the behaviour policy, as in
n-step SAC and DrQ-v2.
Shapes: N transitions, D obs size, A action size, B batch.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import safetensors.numpy as stnp
import torch

from hil.codec import safetensors_metadata
from hil.messages import TransitionBatch
from hil.policy import atomic_write_bytes
from hil.vision import select_views

__all__ = ["Buffer", "ReplayStore"]

_FIELDS = ("obs", "action", "reward", "next_obs", "terminated")
_KEYS = ("source", "episode", "step")  # where a row came from: the n-step walk follows these
_BATCH = (*_FIELDS, "discount")
_DEMO_SOURCE = -1  # demos' source code; actors get 0, 1, ... in order of arrival


class Buffer:
    """Fixed-capacity ring of transitions (numpy, float32) with their int64 origin keys."""

    def __init__(self, obs_dim: int, act_dim: int, capacity: int) -> None:
        self.capacity = capacity
        self.data = {
            "obs": np.zeros((capacity, obs_dim), np.float32),
            "action": np.zeros((capacity, act_dim), np.float32),
            "reward": np.zeros(capacity, np.float32),
            "next_obs": np.zeros((capacity, obs_dim), np.float32),
            "terminated": np.zeros(capacity, np.float32),
        }
        # -1 episode never matches a real key, so an unkeyed row is a one-step row.
        self.keys = {k: np.full(capacity, -1, np.int64) for k in _KEYS}
        self.size = 0
        self._next = 0

    def __len__(self) -> int:
        return self.size

    def add(self, **arrays: np.ndarray) -> None:
        """Append rows (a ring: the oldest go first). Keys absent from `arrays` are stored as -1."""
        n = len(arrays["reward"])
        idx = (self._next + np.arange(n)) % self.capacity
        for k in _FIELDS:
            self.data[k][idx] = arrays[k]
        for k in _KEYS:
            self.keys[k][idx] = arrays.get(k, -1)
        self._next = int((self._next + n) % self.capacity)
        self.size = min(self.capacity, self.size + n)

    def sample(self, n: int, rng: np.random.Generator, n_step: int = 1, gamma: float = 0.99) -> dict[str, np.ndarray]:
        """n rows; with n_step > 1 their reward, next_obs, terminated and discount look ahead."""
        idx = rng.integers(0, self.size, size=n)
        out = {k: v[idx] for k, v in self.data.items()}
        out["discount"] = np.full(n, gamma, np.float32)
        if n_step > 1:
            self._look_ahead(out, idx, n_step, gamma)
        return out

    def _look_ahead(self, out: dict[str, np.ndarray], idx: np.ndarray, n_step: int, gamma: float) -> None:
        src, ep, st = (self.keys[k][idx] for k in _KEYS)
        alive = (out["terminated"] == 0) & (ep >= 0)  # rows that may still extend
        reward = out["reward"].astype(np.float64)
        for j in range(1, n_step):
            k = (idx + j) % self.capacity
            ok = alive & (self.keys["source"][k] == src) & (self.keys["episode"][k] == ep) & (self.keys["step"][k] == st + j)
            if self.size < self.capacity:
                ok &= idx + j < self.size
            if not ok.any():
                break
            reward = np.where(ok, reward + gamma ** j * self.data["reward"][k], reward)
            out["next_obs"] = np.where(ok[:, None], self.data["next_obs"][k], out["next_obs"])
            out["terminated"] = np.where(ok, self.data["terminated"][k], out["terminated"])
            out["discount"] = np.where(ok, np.float32(gamma ** (j + 1)), out["discount"])
            alive = ok & (self.data["terminated"][k] == 0)
        out["reward"] = reward.astype(np.float32)


class ReplayStore:
    """`obs_dim` is the stored (wire) observation's size. With `views` = (head, view, V) the rows
    hold V image-feature views after a head of `head` floats (hil.vision): `sample` gives each
    row's obs and next_obs one view each, drawn independently (DrQ at sampling time), so the
    batch's observations are (B, head + view)."""

    def __init__(self, obs_dim: int, act_dim: int, capacity: int, interventions_to_demo: bool = True,
                 intervention_penalty: float = 0.0, views: tuple[int, int, int] | None = None) -> None:
        if views is not None and views[0] + views[1] * views[2] != obs_dim:
            raise ValueError(f"replay rows of {obs_dim} floats cannot hold a head of {views[0]} and "
                             f"{views[2]} views of {views[1]}")
        self.views = views
        self.demo = Buffer(obs_dim, act_dim, capacity)
        self.online = Buffer(obs_dim, act_dim, capacity)
        self.interventions_to_demo = interventions_to_demo
        self.intervention_penalty = intervention_penalty
        self.penalized = 0  # policy steps that led to a takeover, their reward lowered
        self.seen: set[tuple[str, int, int]] = set()
        self.seqs: dict[str, set[int]] = defaultdict(set)  # received seqs per actor
        self.received = 0  # accepted online transitions
        self.duplicates = 0
        self.intervened = 0
        self._pending: list[dict[str, np.ndarray]] = []
        self._pending_actors: list[str] = []
        self._sources: dict[str, int] = {}  # actor → source code for the n-step keys

    def contiguous_seq(self, actor: str) -> int:
        """Highest seq s such that every seq 1..s of this actor has arrived (0 if none)."""
        got, s = self.seqs.get(actor, set()), 0
        while s + 1 in got:
            s += 1
        return s

    def add_demos(self, arrays: dict[str, np.ndarray]) -> None:
        """Demo rows; with `episode` and `step` arrays they also take part in n-step returns."""
        n = len(arrays["reward"])
        if n:
            keys = {k: arrays[k] for k in ("episode", "step") if k in arrays}
            if len(keys) == 2:
                keys["source"] = np.full(n, _DEMO_SOURCE, np.int64)
            self.demo.add(**{k: arrays[k] for k in _FIELDS}, **keys)

    def ingest(self, batch: TransitionBatch) -> int:
        """Add the batch's new transitions; returns how many were new."""
        self.seqs[batch.actor].add(batch.seq)
        keep = np.array([(batch.actor, int(e), int(s)) not in self.seen for e, s in zip(batch.episode, batch.step)],
                        dtype=bool)
        self.duplicates += int((~keep).sum())
        if not keep.any():
            return 0
        for e, s in zip(batch.episode[keep], batch.step[keep]):
            self.seen.add((batch.actor, int(e), int(s)))
        arrays = {
            "obs": batch.obs[keep], "action": batch.action[keep], "reward": batch.reward[keep],
            "next_obs": batch.next_obs[keep], "terminated": batch.terminated[keep].astype(np.float32),
            "intervened": batch.intervened[keep], "episode": batch.episode[keep], "step": batch.step[keep],
        }
        self._insert(batch.actor, arrays)
        self._pending.append(arrays)
        self._pending_actors.append(batch.actor)
        return int(keep.sum())

    def _insert(self, actor: str, arrays: dict[str, np.ndarray]) -> None:
        n = len(arrays["reward"])
        source = self._sources.setdefault(actor, len(self._sources))
        rows = {k: arrays[k] for k in _FIELDS}
        if self.intervention_penalty:
            rows["reward"] = self._penalize(arrays)
        keys = {"source": np.full(n, source, np.int64), "episode": arrays["episode"].astype(np.int64),
                "step": arrays["step"].astype(np.int64)}
        self.online.add(**rows, **keys)
        self.received += n
        hit = arrays["intervened"].astype(bool)
        self.intervened += int(hit.sum())
        if hit.any() and self.interventions_to_demo:  # HIL-SERL: interventions also join the demo buffer
            self.demo.add(**{k: v[hit] for k, v in rows.items()}, **{k: v[hit] for k, v in keys.items()})

    def _penalize(self, arrays: dict[str, np.ndarray]) -> np.ndarray:
        """Rewards (N,) with the penalty on each policy step followed, in the same episode, by an
        operator step: the step whose outcome made the person take over. The stored segment
        keeps the actor's rewards; the penalty is the learner's treatment, applied on insert."""
        hit = arrays["intervened"].astype(bool)
        episode = arrays["episode"]  # rows in step order; hold steps in between are not in replay
        before = ~hit[:-1] & hit[1:] & (episode[:-1] == episode[1:])
        reward = arrays["reward"].astype(np.float32).copy()
        reward[:-1][before] -= np.float32(self.intervention_penalty)
        self.penalized += int(before.sum())
        return reward

    def sample(self, batch_size: int, demo_ratio: float, rng: np.random.Generator, n_step: int = 1,
               gamma: float = 0.99) -> dict[str, torch.Tensor]:
        """A mixed batch: obs (B,D), action (B,A), reward (B,), next_obs (B,D), terminated (B,),
        discount (B,) = γ^k on the bootstrap of a k-step return (k = 1 when n_step = 1)."""
        n_demo = int(round(batch_size * demo_ratio)) if len(self.demo) else 0
        parts = [self.online.sample(batch_size - n_demo, rng, n_step, gamma)]
        if n_demo:
            parts.append(self.demo.sample(n_demo, rng, n_step, gamma))
        batch = {k: np.concatenate([p[k] for p in parts]) for k in _BATCH}
        if self.views is not None:
            head, view, n_views = self.views
            for k in ("obs", "next_obs"):
                batch[k] = select_views(batch[k], head, view, n_views, rng.integers(0, n_views, batch_size))
        return {k: torch.from_numpy(v) for k, v in batch.items()}

    # -- persistence -------------------------------------------------------------------------
    @property
    def has_pending(self) -> bool:
        return bool(self._pending)

    def persist(self, folder: Path, index: int, persisted_seqs: dict[str, int]) -> Path | None:
        """Write the transitions added since the last call as segment `index`."""
        if not self._pending:
            return None
        tensors = {k: np.concatenate([p[k] for p in self._pending]) for k in self._pending[0]}
        actors = [a for a, p in zip(self._pending_actors, self._pending) for _ in range(len(p["reward"]))]
        names = sorted(set(actors))
        tensors["actor_index"] = np.array([names.index(a) for a in actors], dtype=np.int64)
        meta = {"actors": json.dumps(names), "persisted": json.dumps(persisted_seqs)}
        path = Path(folder) / f"seg-{index:06d}.safetensors"
        atomic_write_bytes(path, stnp.save(tensors, metadata=meta))
        self._pending.clear()
        self._pending_actors.clear()
        return path

    def load_segment(self, path: Path) -> None:
        data = path.read_bytes()
        tensors = stnp.load(data)
        header = safetensors_metadata(data)
        names = json.loads(header["actors"])
        for i, actor in enumerate(names):
            rows = tensors["actor_index"] == i
            arrays = {k: v[rows] for k, v in tensors.items() if k != "actor_index"}
            for e, s in zip(arrays["episode"], arrays["step"]):
                self.seen.add((actor, int(e), int(s)))
            self._insert(actor, arrays)
        for actor, seq in json.loads(header["persisted"]).items():
            self.seqs[actor].update(range(1, int(seq) + 1))
