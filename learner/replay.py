"""Replay for RLPD: a demo buffer (demos and interventions) and an online buffer.

Batches mix both at `demo_ratio` (RLPD's symmetric sampling, 0.5). Intervened
transitions go to both buffers (HIL-SERL). Transitions are de-duplicated by
(actor, episode, step), persisted as append-only safetensors segments, and
reloaded on restart, so nothing an actor sent is lost or counted twice.
Shapes: N transitions, D obs size, A action size.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import safetensors.numpy as stnp
import torch

from hil.messages import TransitionBatch
from hil.policy import atomic_write_bytes

__all__ = ["Buffer", "ReplayStore"]

_FIELDS = ("obs", "action", "reward", "next_obs", "terminated")


class Buffer:
    """Fixed-capacity ring of transitions (numpy, float32)."""

    def __init__(self, obs_dim: int, act_dim: int, capacity: int) -> None:
        self.capacity = capacity
        self.data = {
            "obs": np.zeros((capacity, obs_dim), np.float32),
            "action": np.zeros((capacity, act_dim), np.float32),
            "reward": np.zeros(capacity, np.float32),
            "next_obs": np.zeros((capacity, obs_dim), np.float32),
            "terminated": np.zeros(capacity, np.float32),
        }
        self.size = 0
        self._next = 0

    def __len__(self) -> int:
        return self.size

    def add(self, **arrays: np.ndarray) -> None:
        n = len(arrays["reward"])
        idx = (self._next + np.arange(n)) % self.capacity
        for k in _FIELDS:
            self.data[k][idx] = arrays[k]
        self._next = int((self._next + n) % self.capacity)
        self.size = min(self.capacity, self.size + n)

    def sample(self, n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        idx = rng.integers(0, self.size, size=n)
        return {k: v[idx] for k, v in self.data.items()}


class ReplayStore:
    def __init__(self, obs_dim: int, act_dim: int, capacity: int) -> None:
        self.demo = Buffer(obs_dim, act_dim, capacity)
        self.online = Buffer(obs_dim, act_dim, capacity)
        self.seen: set[tuple[str, int, int]] = set()
        self.seqs: dict[str, set[int]] = defaultdict(set)  # received seqs per actor
        self.received = 0  # accepted online transitions
        self.duplicates = 0
        self.intervened = 0
        self._pending: list[dict[str, np.ndarray]] = []
        self._pending_actors: list[str] = []

    def contiguous_seq(self, actor: str) -> int:
        """Highest seq s such that every seq 1..s of this actor has arrived (0 if none)."""
        got, s = self.seqs.get(actor, set()), 0
        while s + 1 in got:
            s += 1
        return s

    def add_demos(self, arrays: dict[str, np.ndarray]) -> None:
        if len(arrays["reward"]):
            self.demo.add(**{k: arrays[k] for k in _FIELDS})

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
        self.online.add(**{k: arrays[k] for k in _FIELDS})
        self.received += n
        hit = arrays["intervened"].astype(bool)
        if hit.any():  # interventions also join the demo buffer
            self.demo.add(**{k: arrays[k][hit] for k in _FIELDS})
            self.intervened += int(hit.sum())

    def sample(self, batch_size: int, demo_ratio: float, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        n_demo = int(round(batch_size * demo_ratio)) if len(self.demo) else 0
        parts = [self.online.sample(batch_size - n_demo, rng)]
        if n_demo:
            parts.append(self.demo.sample(n_demo, rng))
        return {k: torch.from_numpy(np.concatenate([p[k] for p in parts])) for k in _FIELDS}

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
        header = json.loads(data[8 : 8 + int.from_bytes(data[:8], "little")])["__metadata__"]
        names = json.loads(header["actors"])
        for i, actor in enumerate(names):
            rows = tensors["actor_index"] == i
            arrays = {k: v[rows] for k, v in tensors.items() if k != "actor_index"}
            for e, s in zip(arrays["episode"], arrays["step"]):
                self.seen.add((actor, int(e), int(s)))
            self._insert(actor, arrays)
        for actor, seq in json.loads(header["persisted"]).items():
            self.seqs[actor].update(range(1, int(seq) + 1))
