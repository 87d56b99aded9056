"""Demo episodes (MCAP) → transition arrays in the learner's action space.

Policy mode: obs = state, action = the sent action. Residual mode: obs = state ⊕
base action ⊕ phase one-hot (the skill's search is insert, as the actor has it) and
action = δa = (proposal − base) / α(phase), clipped: the actor's own label for a step, so
demos of the nominal skill teach the residual to stay at zero where the skill is right.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from hil.records import read_episode
from hil.residual import alpha_at, phase_index, residual_equivalent, residual_features

__all__ = ["demo_files", "load_demo_transitions", "data_hash", "episode_image_features", "classifier_labels",
           "sparse_demo_labels"]



def demo_files(folder: str | Path) -> list[Path]:
    files = sorted(Path(folder).rglob("*.mcap"))
    if not files:
        raise FileNotFoundError(f"no demo .mcap files under {folder}")
    return files


def data_hash(files: list[Path]) -> str:
    h = hashlib.sha256()
    for f in files:
        h.update(f.name.encode())
        h.update(hashlib.sha256(f.read_bytes()).digest())
    return h.hexdigest()


def _phase_index(phase: str) -> int:
    """The actor's phase index for a recorded phase name: the skill's spiral search is part of
    insert, as the actor's one-hot has it (hil.residual.phase_index)."""
    return phase_index(phase)


def _features(step: dict, obs_key: str, base: list[float], phase: str, head=None) -> np.ndarray:
    state = np.asarray(step[obs_key], np.float32)
    return residual_features(state if head is None else head(state), np.asarray(base, np.float32), _phase_index(phase))


def episode_image_features(path: Path, steps: list[dict], vision) -> np.ndarray:
    """(N + 1, V·C·F) every view's features of each step's observation frames, then of the last
    step's next frames (hil.vision.ImageFeatures). Needs the frames of every step and of the
    reset (at log time 0), as the recorder writes them with record_frames_every = 1."""
    from hil.records import read_frames, read_topics

    frames = read_frames(read_topics(path))
    times = [0] + [int(s["cell_time_s"] * 1e9) for s in steps]
    missing = [t for t in times if not all(c in frames.get(t, {}) for c in vision.cameras)]
    if missing:
        raise ValueError(f"{path}: {len(missing)} of {len(times)} observations have no frames of "
                         f"{'/'.join(vision.cameras)} (a vision block needs demos recorded with those cameras, "
                         f"every step: actor.record_frames_every = 1)")
    return np.stack([vision.views(frames[t]) for t in times])


def classifier_labels(model):
    """A sparse block's labels for a demo episode, as its actors label their own steps (HIL-SERL):
    reward 1 at the first step whose after-step frames and state the admitted classifier
    (rewards.runtime.ClassifierReward) calls a success, and there the learner's episode ends.
    `labels(path, steps)` → (rewards (N,), index of that step or None when it never fires).
    Needs the frames after every step, as a vision block records its demos."""
    from hil.records import read_frames, read_topics
    from hil.rewards.frames import CAMERAS

    def labels(path: Path, steps: list[dict]) -> tuple[np.ndarray, int | None]:
        frames = read_frames(read_topics(path))
        rewards = np.zeros(len(steps), np.float32)
        for i, s in enumerate(steps):
            after = frames.get(int(s["cell_time_s"] * 1e9), {})
            if not all(c in after for c in CAMERAS):
                raise ValueError(f"{path}: step {i} has no {'/'.join(CAMERAS)} frames after it: a sparse block's "
                                 f"demos are labeled by the classifier from every step's frames (record them with "
                                 f"actor.record_frames_every = 1 and both cameras)")
            if model.probability(after, np.asarray(s["next_obs"], np.float32)) >= model.threshold:
                rewards[i] = 1.0
                return rewards, i
        return rewards, None
    return labels


def sparse_demo_labels(cfg, who: str):
    """`classifier_labels` over the block's admitted classifier when its reward is sparse (the
    demos were recorded under the shaped terms); None otherwise. `who` names the reader."""
    if not cfg.reward.sparse:
        return None
    from hil.rewards.runtime import ClassifierReward

    return classifier_labels(ClassifierReward(cfg.reward.classifier, cfg.reward, who))


def load_demo_transitions(files: list[Path], mode: str = "policy",
                          alpha: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0),
                          clock_horizon: int = 0, keep=None, base_actions=None, vision=None,
                          labels=None) -> dict[str, np.ndarray]:
    """Transition arrays of demo episodes; with clock_horizon > 0 (the cell's max_episode_steps)
    obs and next_obs end with the episode clock t / clock_horizon, as the actor's do. `keep(step)`
    selects steps (the operator's, for corrections); every step by default. `base_actions(steps)`
    → (N, 4): the base under the residual along an episode, when it is not the one recorded (a
    residual over an ACT base learns from demos the skill recorded). With `vision`
    (hil.vision.ImageFeatures) obs are the actor's image layout: proprioception in place of the
    state, every view's features after the rest. `labels` (`classifier_labels`) replaces the
    recorded rewards, and ends each episode's transitions at the classifier's first success."""
    head = None
    if vision is not None:
        from hil.vision import proprio as head
    rows: dict[str, list] = {k: [] for k in ("obs", "action", "reward", "next_obs", "terminated", "episode", "step")}
    for episode, f in enumerate(files):
        steps, _ = read_episode(f)
        images = episode_image_features(f, steps, vision) if vision is not None and steps else None
        if mode == "residual" and base_actions is not None:
            bases = base_actions(steps)
            steps = [{**s, "base_action": bases[i]} for i, s in enumerate(steps)]
        rewards, last = (np.array([s["reward"] for s in steps], np.float32), None) if labels is None \
            else labels(f, steps)
        for i, s in enumerate(steps):
            if last is not None and i > last:
                break  # the learner's episode ended at the classifier's success
            if keep is not None and not keep(s):
                continue
            if mode == "residual":
                nxt = steps[i + 1] if i + 1 < len(steps) else s
                obs = _features(s, "obs", s["base_action"], s["phase"], head)
                next_obs = _features(s, "next_obs", nxt["base_action"], nxt["phase"], head)
                # The label is what the skill proposed, before Π_C, as the actor labels its own
                # steps: from `sent` it would carry the projection's clipping, which the residual
                # then adds on top of the base and Π_C clips once more.
                action = residual_equivalent(np.asarray(s["proposal"]), np.asarray(s["base_action"]),
                                             alpha_at(alpha, _phase_index(s["phase"])))
            else:
                obs, next_obs = np.asarray(s["obs"], np.float32), np.asarray(s["next_obs"], np.float32)
                if head is not None:
                    obs, next_obs = head(obs), head(next_obs)
                action = np.asarray(s["sent"], np.float32)
            if clock_horizon > 0:  # step i's obs is at clock i, its next_obs at i + 1
                obs = np.append(obs, np.float32(i / clock_horizon))
                next_obs = np.append(next_obs, np.float32((i + 1) / clock_horizon))
            if images is not None:
                obs, next_obs = np.concatenate([obs, images[i]]), np.concatenate([next_obs, images[i + 1]])
            rows["obs"].append(obs)
            rows["next_obs"].append(next_obs)
            rows["action"].append(np.asarray(action, np.float32))
            rows["reward"].append(float(rewards[i]))
            rows["terminated"].append(float(s["terminated"] or i == last))
            rows["episode"].append(episode)  # the keys the learner's n-step walk follows
            rows["step"].append(i)
    out = {
        "obs": np.asarray(rows["obs"], np.float32), "action": np.asarray(rows["action"], np.float32),
        "reward": np.asarray(rows["reward"], np.float32), "next_obs": np.asarray(rows["next_obs"], np.float32),
        "terminated": np.asarray(rows["terminated"], np.float32),
        "episode": np.asarray(rows["episode"], np.int64), "step": np.asarray(rows["step"], np.int64),
    }
    for k, v in out.items():
        if not np.all(np.isfinite(v)):
            raise ValueError(f"demo {k} holds NaN/inf values")
    return out
