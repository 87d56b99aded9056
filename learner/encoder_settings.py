"""`hil vision pretrain`'s settings, free of torch: the CLI's parser reads their defaults."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["PretrainConfig"]


@dataclass(frozen=True)
class PretrainConfig:
    epochs: int = 6
    batch_size: int = 128
    lr: float = 1e-3
    width: int = 16
    keypoints: int = 16
    pooled: int = 0  # > 0: the first convolution's maps averaged over a g×g grid beside the keypoints
    shift_px: int = 4  # DrQ shifts during pretraining: the features must stay meaningful under them
    held_out: float = 0.2  # fraction of episodes kept out for the reconstruction error and the probe
    seed: int = 0

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1 or not 0.0 < self.held_out < 1.0 or self.keypoints < 1:
            raise ValueError(f"pretraining needs epochs ≥ 1, batch ≥ 1, keypoints ≥ 1 and 0 < held_out < 1: {self}")
        if not 0 <= self.pooled <= 4:
            raise ValueError(f"pooled must be within 0..4 (a g×g grid; 0 = keypoints only), got {self.pooled}")
