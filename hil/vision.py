"""Image observations for the policy: a frozen frame encoder and the features it caches.

HIL-SERL's policies see camera images through a frozen pretrained encoder. Here the encoder
is pretrained on the cell's own frames (`hil vision pretrain`) and frozen; the actor runs it
once per step on each camera's frame and on `views - 1` shifted copies of it (DrQ's random
shift, ±`shift_px`), and sends all of them with the transition. The learner never runs the
backbone: at sampling time it picks one view per row (`select_views`), so the augmentation
happens at sample time while the features stay cached.

    frame (H, W, 3) uint8  →  FrameEncoder  →  (F,) spatial-softmax keypoints (x, y ∈ [-1, 1]),
                                               then, with `pooled` = g > 0, the first
                                               convolution's maps averaged over a g×g grid

Keypoints say where things are, not how they are turned: a linear probe of the part's yaw in
the gripper (part-askew, the wrist camera before contact) reads R² −0.24 from them and +0.95
from the first convolution's maps pooled 2×2, on the same frozen weights; a part-askew block
with them learned no sooner than with the keypoints alone (NOTES.md).

Observation layouts (D = proprio + residual extras [+ clock], C cameras, F features each):

    wire / replay  (D + V·C·F,)  every view, view 0 unshifted first
    policy         (D + C·F,)    one view: the actor's is view 0 (a prefix of the wire layout)

The policy's proprio part is the robot's own state and wrench (`PROPRIO_FIELDS`): the
fixture-pose estimate and the TCP in the estimated fixture frame are left out.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load as safetensors_load
from safetensors.torch import save as safetensors_save
from torch import nn

from hil.cell.layout import STATE_LAYOUT, state_slice
from hil.codec import safetensors_metadata
from hil.policy import atomic_write_bytes

__all__ = ["FrameEncoder", "EncoderFile", "ImageFeatures", "PROPRIO_FIELDS", "proprio_dim", "proprio",
           "view_offsets", "shift_frames", "select_views", "save_encoder", "load_encoder", "VisionError"]

PROPRIO_FIELDS = ("tcp_pos", "tcp_rotvec", "tcp_linvel", "tcp_angvel", "wrench")  # 18 floats


class VisionError(ValueError):
    """An encoder file that is missing, malformed or not the one the block names."""


def proprio_dim() -> int:
    return sum(n for name, n in STATE_LAYOUT if name in PROPRIO_FIELDS)


def proprio(state: np.ndarray) -> np.ndarray:
    """(S,) cell state → (18,) what a real cell knows of itself: pose, velocities, wrench."""
    return np.concatenate([np.asarray(state[state_slice(f)], np.float32) for f in PROPRIO_FIELDS])


def view_offsets(views: int, shift_px: int) -> np.ndarray:
    """(V, 2) pixel offsets (dy, dx) of each view: (0, 0) first, then ±shift along each axis,
    then the diagonals (V ∈ {1, 5, 9})."""
    s = shift_px
    ring = [(0, 0), (s, 0), (-s, 0), (0, s), (0, -s), (s, s), (s, -s), (-s, s), (-s, -s)]
    if views not in (1, 5, 9):
        raise ValueError(f"vision.views must be 1, 5 or 9, got {views}")
    return np.array(ring[:views], np.int64)


def shift_frames(x: torch.Tensor, offsets: np.ndarray) -> torch.Tensor:
    """(N, 3, H, W) → (V·N, 3, H, W), view-major: each image moved by each (dy, dx), edges
    replicated (DrQ's pad-and-crop)."""
    n, c, h, w = x.shape
    pad = int(np.abs(offsets).max()) if len(offsets) else 0
    padded = nn.functional.pad(x, (pad,) * 4, mode="replicate") if pad else x
    out = [padded[:, :, pad + dy:pad + dy + h, pad + dx:pad + dx + w] for dy, dx in offsets]
    return torch.cat(out)


class SpatialSoftmax(nn.Module):
    """(N, K, H, W) feature maps → (N, 2K) expected (x, y) of each map's softmax, in [-1, 1]."""

    def forward(self, maps: torch.Tensor) -> torch.Tensor:
        n, k, h, w = maps.shape
        p = torch.softmax(maps.reshape(n, k, h * w), dim=-1).reshape(n, k, h, w)
        ys = torch.linspace(-1.0, 1.0, h, dtype=maps.dtype)
        xs = torch.linspace(-1.0, 1.0, w, dtype=maps.dtype)
        ex = (p.sum(2) * xs).sum(-1)
        ey = (p.sum(3) * ys).sum(-1)
        return torch.stack([ex, ey], dim=-1).reshape(n, 2 * k)


class FrameEncoder(nn.Module):
    """One camera's frame (N, 3, 64, 64) in [0, 1] → (N, 2K + width·g²) features; a deep spatial
    autoencoder's encoder (Finn et al. 2016): four convolutions, then a spatial softmax to K
    keypoints, and with `pooled` = g > 0 the first convolution's (N, width, 32, 32) maps
    averaged over a g×g grid beside them (orientation, which keypoints drop)."""

    def __init__(self, width: int = 16, keypoints: int = 16, pooled: int = 0) -> None:
        super().__init__()
        if not 0 <= pooled <= 4:
            raise ValueError(f"pooled must be within 0..4 (a g×g grid; 0 = keypoints only), got {pooled}")
        self.net = nn.Sequential(
            nn.Conv2d(3, width, 5, stride=2, padding=2), nn.ReLU(),
            nn.Conv2d(width, 2 * width, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(2 * width, 2 * width, 3, padding=1), nn.ReLU(),
            nn.Conv2d(2 * width, keypoints, 3, padding=1))
        self.keypoints = SpatialSoftmax()
        self.width, self.n_keypoints, self.pooled = width, keypoints, pooled

    @property
    def features(self) -> int:
        return 2 * self.n_keypoints + self.width * self.pooled ** 2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.pooled:
            return self.keypoints(self.net(x))
        first = self.net[1](self.net[0](x))  # (N, width, H/2, W/2)
        kp = self.keypoints(self.net[2:](first))
        return torch.cat([kp, nn.functional.adaptive_avg_pool2d(first, self.pooled).flatten(1)], dim=1)


@dataclass(frozen=True)
class EncoderFile:
    """A loaded encoder: the frozen net, its file's sha256 and its manifest (config, data, metrics)."""

    net: FrameEncoder
    sha256: str
    manifest: dict

    @property
    def short(self) -> str:
        return "e" + self.sha256[:12]


def save_encoder(path: Path, net: FrameEncoder, manifest: dict) -> str:
    """Write the encoder (weights + architecture + manifest as metadata); returns its sha256."""
    meta = {"kind": "hil_frame_encoder", "width": str(net.width), "keypoints": str(net.n_keypoints),
            "pooled": str(net.pooled),
            "manifest": json.dumps(manifest)}
    data = safetensors_save({k: v.detach().contiguous() for k, v in net.state_dict().items()}, metadata=meta)
    atomic_write_bytes(Path(path), data)
    return hashlib.sha256(data).hexdigest()


def load_encoder(path: str | Path, expect_sha256: str = "") -> EncoderFile:
    """Load a frozen encoder; one `VisionError` line for a missing, malformed or other file."""
    p = Path(path)
    if not p.is_file():
        raise VisionError(f"vision.encoder {str(path)!r}: no such file (pretrain one with `hil vision pretrain`)")
    data = p.read_bytes()
    sha = hashlib.sha256(data).hexdigest()
    if expect_sha256 and sha != expect_sha256:
        raise VisionError(f"vision.encoder {p}: sha256 {sha[:16]}… is not the config's {expect_sha256[:16]}…")
    try:
        meta = safetensors_metadata(data)
        if meta.get("kind") != "hil_frame_encoder":
            raise ValueError("not a hil frame encoder")
        net = FrameEncoder(int(meta["width"]), int(meta["keypoints"]), int(meta.get("pooled", 0)))  # older: 0
        net.load_state_dict(safetensors_load(data), strict=True)
        manifest = json.loads(meta.get("manifest", "{}"))
    except Exception as exc:  # noqa: BLE001 - any failure to read it is the file's
        raise VisionError(f"vision.encoder {p}: not a hil frame encoder ({exc})") from None
    net.eval()
    for q in net.parameters():
        q.requires_grad_(False)  # frozen: nothing downstream trains it
    return EncoderFile(net, sha, manifest)


def select_views(obs: np.ndarray, base_dim: int, view_dim: int, views: int, pick: np.ndarray) -> np.ndarray:
    """(B, base + V·view) wire rows → (B, base + view) policy rows, row i taking view pick[i]."""
    b = obs.shape[0]
    feats = obs[:, base_dim:].reshape(b, views, view_dim)
    return np.concatenate([obs[:, :base_dim], feats[np.arange(b), pick]], axis=1)


class ImageFeatures:
    """The actor's side: every view's features of one step's frames, from the frozen encoder.

    `views(frames)` → (V·C·F,) float32, view-major then camera; zeros (and `bad_frames` + 1) when
    a frame is missing, black or not (H, W, 3): the camera-fault path ends such an episode, and
    its transitions are quarantined, so nothing of a faulted frame reaches the policy's learning."""

    def __init__(self, encoder: EncoderFile, cameras: tuple[str, ...], size: int, views: int, shift_px: int) -> None:
        if not cameras:
            raise VisionError("vision needs cameras: set cell.cameras.names (\"front\", \"wrist\")")
        self.encoder, self.cameras, self.size = encoder, tuple(cameras), size
        self.offsets = view_offsets(views, shift_px)
        self.view_dim = len(self.cameras) * encoder.net.features
        self.dim = len(self.offsets) * self.view_dim
        self.bad_frames = 0

    @property
    def n_views(self) -> int:
        return len(self.offsets)

    def usable(self, frames: dict) -> bool:
        for cam in self.cameras:
            f = frames.get(cam)
            if f is None or f.shape != (self.size, self.size, 3) or int(f.max()) == 0:
                return False
        return True

    @torch.no_grad()
    def views(self, frames: dict) -> np.ndarray:
        if not self.usable(frames):
            self.bad_frames += 1
            return np.zeros(self.dim, np.float32)
        x = torch.from_numpy(np.stack([frames[c] for c in self.cameras])).permute(0, 3, 1, 2).float().div_(255.0)
        f = self.encoder.net(shift_frames(x, self.offsets))  # (V·C, F), view-major
        return f.reshape(-1).numpy().astype(np.float32)


def image_features_of(cfg) -> ImageFeatures | None:
    """The actor's `ImageFeatures` for a config with `vision.encoder`, else None (hil.config.HilConfig)."""
    v = cfg.vision
    if not v.enabled:
        return None
    enc = load_encoder(v.encoder, v.encoder_sha256)
    return ImageFeatures(enc, cfg.cell.cameras.names, cfg.cell.cameras.width, v.views, v.shift_px)


def vision_dims(cfg, features: ImageFeatures) -> tuple[int, int]:
    """(policy observation size, its non-image head's size) with image features; the head is
    proprio ⊕ residual extras ⊕ clock, and a wire row adds the other views (`features.dim`)."""
    from hil.policy import policy_obs_dim

    head = policy_obs_dim(proprio_dim(), cfg.actor.mode, cfg.actor.episode_clock)
    return head + features.view_dim, head


def observation_description(cfg) -> str:
    """What the block's policy saw, in words (the report's line)."""
    v = cfg.vision
    if not v.enabled:
        return "state: the cell's 25 floats, the calibrated fixture-pose estimate among them"
    try:
        enc = load_encoder(v.encoder)
        name, feats = f"{Path(v.encoder).name} (sha256 {enc.sha256[:12]}…)", enc.net.features
    except VisionError:
        name, feats = f"{Path(v.encoder).name} (missing now)", "?"
    cams = cfg.cell.cameras
    head = (f", then a learned head of {v.camera_head} per camera (Linear, LayerNorm, tanh) in the actor and in "
            f"every critic member" if v.camera_head else "")
    return (f"images: {', '.join(cams.names)} at {cams.width} px through the frozen encoder {name}, {feats} features "
            f"per camera{head}; {v.views} views (DrQ shifts ±{v.shift_px} px, one drawn per sampled row); proprioception "
            f"and wrench (18 floats); no fixture estimate (the skill under the residual still reads it)")
