"""The classifier's training settings and the frame collection's camera moves.

Kept free of torch and MuJoCo: `hil`'s argument parser reads these defaults for every
subcommand's `--help`, and importing torch there cost each `hil` call ~1.5 s.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["TrainConfig", "SHIFTED_EPISODES", "CAMERA_SHIFT_MM", "CLASSIFIER_INPUTS"]

# `hil reward collect`'s camera-pose randomization (NOTES.md, the classifier's challenge): after
# the ordinary episodes, this many more a slice with both cameras moved from their mounts by up
# to this much on each axis (mm; the challenge's own range, on other seeds).
SHIFTED_EPISODES = 40
CAMERA_SHIFT_MM = 15.0


# What a classifier reads: the two cameras alone, or with the TCP's height (the default), or with
# the height and the wrist wrench. The height is what survives a moved camera; the wrench, tared
# at reset, drifts (the challenge's sensor_drift category shows what that costs).
CLASSIFIER_INPUTS = ("images", "images+height", "images+height+wrench")


@dataclass(frozen=True)
class TrainConfig:
    """`hil reward train`'s settings (saved in the model card)."""

    epochs: int = 8
    batch_size: int = 64
    lr: float = 1e-3
    held_out_fraction: float = 0.25  # of episodes
    target_fpr: float = 0.01  # on held-out negatives
    exclude_categories: tuple[str, ...] = ()  # e.g. ("near_miss", "partial") for a deliberately weak model
    seed: int = 0
    width: int = 16
    # Training-time augmentation (`augment`): random shifts of up to this many px per camera, and
    # colour jitter of this strength; 0 and 0.0 = none (the first waves' classifier).
    shift_px: int = 4
    jitter: float = 0.4
    inputs: str = "images+height"  # one of CLASSIFIER_INPUTS
