"""The classifier at run time, in the actor: probability, reward, disagreement, ambiguity.

The classifier supplies the success part of the reward; the evaluator still judges
success. Both are logged on every step; a rolling disagreement rate is kept, and a
probability inside the ambiguity band, or a classifier/evaluator conflict at episode
end, raises a `RewardEvent` (the reset issue turns it into a training freeze).
"""

from __future__ import annotations

import hashlib
import json
from collections import deque
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from hil.config import HilConfig, RewardConfig
from hil.events import RewardEvent
from hil.rewards.challenge import admission
from hil.rewards.classifier import file_sha256, load_classifier
from hil.rewards.frames import CAMERAS, proprio_of

__all__ = ["ClassifierReward", "DisagreementMonitor", "reward_version", "reward_spec", "reward_description",
           "PRIVILEGED_TERMS"]


# The shaped terms that read the true hole pose (hil.cell.reward_terms): a real cell knows neither.
PRIVILEGED_TERMS = ("pose_progress", "depth_progress", "success")


def reward_spec(cfg: HilConfig) -> dict:
    """Everything that defines the reward: terms and weights, classifier hash and threshold. A
    sparse reward has no terms at all: the classifier's decision is the whole of it."""
    spec = {"terms": asdict(cfg.cell.reward), "source": "terms"}
    if cfg.reward.classifier:
        card = json.loads(Path(cfg.reward.classifier).with_suffix(".card.json").read_text())
        spec.update(source="classifier", classifier_sha256=file_sha256(Path(cfg.reward.classifier)),
                    threshold=card["threshold"])
        if cfg.reward.sparse:
            # HIL-SERL's episode: 1 at the classifier's first success, which ends the learner's
            # episode; the demos relabeled the same way (a different semantics, a different version)
            spec.update(source="classifier_sparse", terms={}, learner_episode_end="classifier_first_positive",
                        demos="classifier")
    return spec


def reward_description(cfg: HilConfig) -> str:
    """The reward a block used, in words (the report's line)."""
    if not cfg.reward.classifier:
        return ("shaped terms: approach and depth progress and a success proxy from the true hole pose, force, "
                "jerk, workspace and protective-stop penalties")
    name = Path(cfg.reward.classifier).name
    card = json.loads(Path(cfg.reward.classifier).with_suffix(".card.json").read_text())
    reads = {"images": "the front and wrist frames",
             "images+height": "the front and wrist frames and the TCP's height",
             "images+height+wrench": "the front and wrist frames, the TCP's height and the wrist wrench"}.get(
        card.get("inputs", "images"), card.get("inputs", "images"))
    if cfg.reward.sparse:
        return (f"sparse: the admitted classifier's success alone ({name}, reading {reads}): 1 at its first "
                "success, which ends the learner's episode (the cell's goes on to the evaluator's end), 0 before; "
                "the demos labeled the same way; no shaped term, nothing from the true hole pose")
    return (f"shaped terms with the admitted classifier's success ({name}, reading {reads}) in place of the success "
            "proxy; the progress terms still read the true hole pose")


def reward_version(cfg: HilConfig) -> str:
    """Short hash of the reward spec; every transition carries it."""
    blob = json.dumps(reward_spec(cfg), sort_keys=True, separators=(",", ":")).encode()
    return "r" + hashlib.sha256(blob).hexdigest()[:12]


class DisagreementMonitor:
    def __init__(self, window: int) -> None:
        self.window: deque[bool] = deque(maxlen=window)
        self.total = self.disagreements = 0

    def update(self, classifier_success: bool, evaluator_success: bool) -> float:
        d = classifier_success != evaluator_success
        self.window.append(d)
        self.total += 1
        self.disagreements += d
        return self.rate

    @property
    def rate(self) -> float:
        return sum(self.window) / len(self.window) if self.window else 0.0


class ClassifierReward:
    """Loads an admitted classifier (refuses any other) and scores one step's two frames."""

    def __init__(self, path: str | Path, cfg: RewardConfig, actor: str = "") -> None:
        self.verdict = admission(Path(path))  # raises AdmissionError for an unadmitted file
        self.model, self.card = load_classifier(Path(path))
        self.threshold = self.card.threshold
        self.cfg, self.actor = cfg, actor
        self.monitor = DisagreementMonitor(cfg.disagreement_window)
        self.events: list[RewardEvent] = []
        self._in_band = False

    @torch.no_grad()
    def probability(self, frames: dict[str, np.ndarray], state: np.ndarray | None = None) -> float:
        """One step's success probability from its two frames and, for a classifier that reads
        proprioception, the state vector after the step (STATE_DIM,)."""
        images = np.stack([frames[c] for c in CAMERAS])[None]
        proprio = proprio_of(state)[None, self.model.columns] if self.model.columns and state is not None else None
        return float(self.model.probability(images, proprio)[0])

    def observe(self, episode: int, step: int, prob: float, evaluator_success: bool, cell_time_s: float) -> bool:
        """Log one step; returns the classifier's success decision."""
        decided = prob >= self.threshold
        rate = self.monitor.update(decided, evaluator_success)
        lo, hi = self.cfg.ambiguity_band
        in_band = lo < prob < hi
        if in_band and not self._in_band:  # one event per entry into the band
            self.events.append(RewardEvent(self.actor, episode, step, "ambiguity_band", prob, evaluator_success,
                                           rate, cell_time_s))
        self._in_band = in_band
        return decided

    def end_episode(self, episode: int, step: int, prob: float, evaluator_success: bool, cell_time_s: float) -> None:
        if (prob >= self.threshold) != evaluator_success:
            self.events.append(RewardEvent(self.actor, episode, step, "episode_conflict", prob, evaluator_success,
                                           self.monitor.rate, cell_time_s))
        self._in_band = False

    def drain_events(self) -> list[RewardEvent]:
        out, self.events = self.events, []
        return out
