"""The success classifier: a small CNN over the front and wrist cameras and, by default, the
TCP's height (`hil reward train`).

Input: (B, 2, 64, 64, 3) uint8 frames → (B, 6, 64, 64) float in [0, 1]. Three strided
convolutions and a global average pool keep inference well under a millisecond per
step on one core. `inputs` = "images+height" (the default) adds the TCP's height from the
arm's kinematics, standardized with the training set's mean and spread, through a small
layer beside the image features: frames alone judge insertion depth by how much peg a camera
sees, which a camera moved by a centimetre changes more than 3 mm of depth does (NOTES.md,
the classifier's challenge). The decision threshold is chosen on a held-out split (by episode)
for a target false-positive rate. Saved as safetensors with a model card (JSON).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from safetensors.torch import load as safetensors_load
from safetensors.torch import save as safetensors_save
import torch
from torch import nn

from hil.codec import safetensors_metadata
from hil.policy import atomic_write_bytes
from hil.rewards.frames import CATEGORIES, PROPRIO_FIELDS, FrameSet
from hil.rewards.settings import CLASSIFIER_INPUTS, TrainConfig

__all__ = ["RewardCNN", "TrainConfig", "ModelCard", "train_classifier", "save_classifier", "load_classifier",
           "choose_threshold", "file_sha256", "augment", "proprio_columns", "scores", "ClassifierInputError"]


class ClassifierInputError(ValueError):
    """Frames without what the classifier reads (proprioception in a set collected before it)."""


def proprio_columns(inputs: str) -> list[int]:
    """Which `PROPRIO_FIELDS` columns a classifier with these `inputs` reads."""
    if inputs not in CLASSIFIER_INPUTS:
        raise ClassifierInputError(f"classifier inputs must be one of {', '.join(CLASSIFIER_INPUTS)}, got {inputs!r}")
    names = {"images": (), "images+height": ("tcp_height_m",),
             "images+height+wrench": PROPRIO_FIELDS}[inputs]
    return [PROPRIO_FIELDS.index(n) for n in names]


class RewardCNN(nn.Module):
    """Images → 2·width pooled features → logit; with `inputs` beyond "images" the standardized
    proprioceptive values it reads (B, proprio_dim) join the pooled features through a small
    layer. `columns`: which `PROPRIO_FIELDS` those are."""

    def __init__(self, width: int = 16, inputs: str = "images") -> None:
        super().__init__()
        self.inputs, self.columns = inputs, proprio_columns(inputs)
        proprio_dim = len(self.columns)
        conv = [nn.Conv2d(6, width, 5, stride=2, padding=2), nn.ReLU(),
                nn.Conv2d(width, 2 * width, 3, stride=2, padding=1), nn.ReLU(),
                nn.Conv2d(2 * width, 2 * width, 3, stride=2, padding=1), nn.ReLU(),
                nn.AdaptiveAvgPool2d(1), nn.Flatten()]
        if proprio_dim:
            self.net = nn.Sequential(*conv)
            self.proprio = nn.Sequential(nn.Linear(proprio_dim, 32), nn.ReLU())
            self.head = nn.Sequential(nn.Linear(2 * width + 32, 32), nn.ReLU(), nn.Linear(32, 1))
            self.register_buffer("proprio_mean", torch.zeros(proprio_dim))
            self.register_buffer("proprio_std", torch.ones(proprio_dim))
        else:  # the images-only layout of the first classifiers (their files load unchanged)
            self.net = nn.Sequential(*conv, nn.Linear(2 * width, 1))
        self.width, self.proprio_dim = width, proprio_dim

    @staticmethod
    def prepare(images: np.ndarray) -> torch.Tensor:
        """(B, 2, H, W, 3) uint8 → (B, 6, H, W) float32."""
        x = torch.from_numpy(np.ascontiguousarray(images))
        b, c, h, w, _ = x.shape
        return x.permute(0, 1, 4, 2, 3).reshape(b, c * 3, h, w).float().div_(255.0)

    def prepare_proprio(self, proprio: np.ndarray | None) -> torch.Tensor | None:
        """(B, proprio_dim) raw values → standardized float32; None for an images-only model."""
        if not self.proprio_dim:
            return None
        if proprio is None or np.shape(proprio)[-1] != self.proprio_dim:
            raise ClassifierInputError(f"this classifier reads {self.proprio_dim} proprioceptive value(s) beside the "
                                       f"frames; got {None if proprio is None else np.shape(proprio)}")
        p = torch.from_numpy(np.ascontiguousarray(proprio, np.float32))
        return (p - self.proprio_mean) / self.proprio_std

    def forward(self, x: torch.Tensor, proprio: torch.Tensor | None = None) -> torch.Tensor:
        if not self.proprio_dim:
            return self.net(x).squeeze(-1)
        return self.head(torch.cat([self.net(x), self.proprio(proprio)], -1)).squeeze(-1)

    @torch.no_grad()
    def probability(self, images: np.ndarray, proprio: np.ndarray | None = None) -> np.ndarray:
        """(B, 2, H, W, 3) uint8 and (B, proprio_dim) raw values → (B,) success probability."""
        return torch.sigmoid(self(self.prepare(images), self.prepare_proprio(proprio))).numpy()


def augment(x: torch.Tensor, rng: np.random.Generator, shift_px: int, jitter: float) -> torch.Tensor:
    """Training-time augmentation of a batch (B, 2·3, H, W) in [0, 1], each camera of each sample
    on its own: a random shift of up to ±`shift_px` (replicate-padded, then cropped back: DrQ's
    shift, for a camera mounted a few millimetres off), then brightness ×U(1 ± jitter), contrast
    ×U(1 ± jitter/2) and a per-channel gain ×U(1 ± jitter/4) (for lighting). Never at inference."""
    b, c, h, w = x.shape
    n = b * (c // 3)  # one image per sample and camera
    if shift_px > 0:
        padded = nn.functional.pad(x, (shift_px,) * 4, mode="replicate").view(n, 3, h + 2 * shift_px, w + 2 * shift_px)
        dy, dx = (torch.from_numpy(v) for v in rng.integers(0, 2 * shift_px + 1, (2, n)))
        rows = (dy[:, None] + torch.arange(h))[:, None, :, None]  # (n, 1, h, 1): each image's own crop
        cols = (dx[:, None] + torch.arange(w))[:, None, None, :]
        out = padded[torch.arange(n)[:, None, None, None], torch.arange(3)[None, :, None, None], rows, cols]
        out = out.reshape(b, c, h, w)
    else:
        out = x.clone()
    if jitter > 0:
        v = out.view(n, 3, h, w)
        mean = v.mean(dim=(1, 2, 3), keepdim=True)
        bright = torch.from_numpy(rng.uniform(1 - jitter, 1 + jitter, (n, 1, 1, 1)).astype(np.float32))
        contrast = torch.from_numpy(rng.uniform(1 - jitter / 2, 1 + jitter / 2, (n, 1, 1, 1)).astype(np.float32))
        gain = torch.from_numpy(rng.uniform(1 - jitter / 4, 1 + jitter / 4, (n, 3, 1, 1)).astype(np.float32))
        v.sub_(mean).mul_(contrast).add_(mean).mul_(bright * gain).clamp_(0, 1)
    return out


@dataclass(frozen=True)
class ModelCard:
    data_hash: str
    label_policy: str
    threshold: float
    target_fpr: float
    held_out: dict  # fpr, tpr, negatives, positives
    train: dict  # TrainConfig as a dict, samples per category
    width: int
    inputs: str = "images"  # CLASSIFIER_INPUTS; cards written before proprioception read images only
    proprio_fields: tuple[str, ...] = ()  # the PROPRIO_FIELDS the classifier reads, in order


def choose_threshold(neg_scores: np.ndarray, target_fpr: float) -> float:
    """The lowest threshold whose false-positive rate on these negatives is ≤ target."""
    if len(neg_scores) == 0:
        return 0.5
    s = np.sort(neg_scores)[::-1]
    allowed = int(np.floor(target_fpr * len(s)))  # negatives that may score at or above it
    return float(min(1.0, np.nextafter(s[allowed], 1.0))) if allowed < len(s) else 0.0


def _rates(p: np.ndarray, y: np.ndarray, thr: float) -> dict:
    pos, neg = y == 1, y == 0
    return {"fpr": float((p[neg] >= thr).mean()) if neg.any() else 0.0,
            "tpr": float((p[pos] >= thr).mean()) if pos.any() else float("nan"),
            "negatives": int(neg.sum()), "positives": int(pos.sum())}


def _proprio(data: FrameSet, columns: list[int]) -> np.ndarray | None:
    if not columns:
        return None
    if data.proprio is None:
        raise ClassifierInputError("these frames carry no proprioception (collected before it was recorded): run "
                                   "`hil reward collect` again, or train with --inputs images")
    return data.proprio[:, columns]


def scores(model: RewardCNN, data: FrameSet, batch: int = 256) -> np.ndarray:
    """(N,) success probabilities of every frame of `data` (its proprioception where the model reads it)."""
    proprio = _proprio(data, model.columns)
    return np.concatenate([model.probability(data.images[i:i + batch], None if proprio is None else proprio[i:i + batch])
                           for i in range(0, len(data), batch)]) if len(data) else np.zeros(0, np.float32)


def train_classifier(data: FrameSet, cfg: TrainConfig, progress=None) -> tuple[RewardCNN, ModelCard]:
    columns = proprio_columns(cfg.inputs)
    _proprio(data, columns)  # refused before any training
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    episodes = np.unique(data.episode)
    held = rng.choice(episodes, max(1, int(round(cfg.held_out_fraction * len(episodes)))), replace=False)
    held_mask = np.isin(data.episode, held)
    train_mask = ~held_mask
    for name in cfg.exclude_categories:  # left out entirely: the model and its threshold never see them
        train_mask &= data.category != CATEGORIES.index(name)
        held_mask &= data.category != CATEGORIES.index(name)
    train, val = data.subset(train_mask), data.subset(held_mask)
    model = RewardCNN(cfg.width, cfg.inputs)
    train_proprio = _proprio(train, columns)
    if columns:
        model.proprio_mean.copy_(torch.from_numpy(train_proprio.mean(0)))
        model.proprio_std.copy_(torch.from_numpy(train_proprio.std(0) + 1e-6))
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    y = torch.from_numpy(train.label.astype(np.float32))
    pos_weight = torch.tensor(max(1.0, float((y == 0).sum()) / max(1.0, float(y.sum()))))
    loss_fn = nn.BCEWithLogitsLoss(pos_weight=pos_weight)
    n = len(train)
    for epoch in range(cfg.epochs):
        order = rng.permutation(n)
        total = 0.0
        for i in range(0, n, cfg.batch_size):
            idx = order[i:i + cfg.batch_size]
            x = RewardCNN.prepare(train.images[idx])
            if cfg.shift_px or cfg.jitter:  # the challenge's shifted cameras and lights are not in training
                x = augment(x, rng, cfg.shift_px, cfg.jitter)
            elif rng.random() < 0.5:  # the first waves' brightness jitter alone
                x = (x * float(rng.uniform(0.7, 1.3))).clamp_(0, 1)
            loss = loss_fn(model(x, model.prepare_proprio(None if train_proprio is None else train_proprio[idx])), y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        if progress:
            progress(epoch + 1, cfg.epochs, total / max(1, n))
    model.eval()
    p = scores(model, val)
    thr = choose_threshold(p[val.label == 0], cfg.target_fpr)
    counts = {c: int((train.category == i).sum()) for i, c in enumerate(CATEGORIES)}
    card = ModelCard(data.data_hash(), data.label_policy, thr, cfg.target_fpr, _rates(p, val.label, thr),
                     {**asdict(cfg), "samples": counts, "collection": data.collection}, cfg.width, cfg.inputs,
                     tuple(PROPRIO_FIELDS[c] for c in columns))
    return model, card


def file_sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def save_classifier(model: RewardCNN, card: ModelCard, path: Path) -> Path:
    """Weights to `path` (safetensors, card in its metadata) and the card beside it (.card.json)."""
    path = Path(path)
    blob = safetensors_save({k: v.contiguous() for k, v in model.state_dict().items()},
                        metadata={"card": json.dumps(asdict(card))})
    atomic_write_bytes(path, blob)
    atomic_write_bytes(path.with_suffix(".card.json"), json.dumps(asdict(card), indent=2).encode())
    return path


def load_classifier(path: Path) -> tuple[RewardCNN, ModelCard]:
    data = Path(path).read_bytes()
    meta = safetensors_metadata(data)
    raw = json.loads(meta["card"])
    card = ModelCard(**{**raw, "proprio_fields": tuple(raw.get("proprio_fields", ()))})
    model = RewardCNN(card.width, card.inputs)
    model.load_state_dict(safetensors_load(data))  # safetensors: no pickle
    model.eval()
    return model, card
