"""Pretraining the frozen frame encoder on the cell's own frames (`hil vision pretrain`).

ImageNet weights cannot be fetched here, so the encoder learns from the cell: a deep spatial
autoencoder (Finn et al. 2016). Each camera's frame, moved by a random DrQ shift, goes
through `hil.vision.FrameEncoder` to K keypoints; a small decoder, told which camera it is,
reconstructs the same (shifted) frame at 32×32. Nothing privileged is a target: only pixels.

What the features carry is measured, not assumed: a ridge probe from the frozen features to
the peg tip's true height over the fixture (`depth_m`, the frames' label, never a training
target) on held-out episodes gives R², written to the manifest beside the reconstruction error.

Shapes: frames (N, C, 64, 64, 3) uint8; features (N, C·2K).
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from torch import nn

from hil.rewards.frames import CAMERAS, FrameSet
from hil.learner.encoder_settings import PretrainConfig
from hil.vision import FrameEncoder, save_encoder, shift_frames

__all__ = ["PretrainConfig", "pretrain_encoder", "encode_frames", "ridge_r2"]


class _Decoder(nn.Module):
    """(N, 2K) keypoints ⊕ camera one-hot (N, C) → (N, 3, 32, 32) in [0, 1]."""

    def __init__(self, features: int, cameras: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(features + cameras, 256), nn.ReLU(), nn.Linear(256, 3 * 32 * 32))

    def forward(self, z: torch.Tensor, cam: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.net(torch.cat([z, cam], dim=1))).view(-1, 3, 32, 32)


def _images(data: FrameSet, rows: np.ndarray) -> torch.Tensor:
    """(n, C, H, W, 3) uint8 rows → (n·C, 3, H, W) float in [0, 1], sample-major."""
    x = torch.from_numpy(np.ascontiguousarray(data.images[rows]))
    n, c, h, w, _ = x.shape
    return x.reshape(n * c, h, w, 3).permute(0, 3, 1, 2).float().div_(255.0)


@torch.no_grad()
def encode_frames(net: FrameEncoder, images: np.ndarray, batch: int = 512) -> np.ndarray:
    """(N, C, H, W, 3) uint8 → (N, C·F) features of the unshifted frames."""
    out = []
    for i in range(0, len(images), batch):
        x = torch.from_numpy(np.ascontiguousarray(images[i:i + batch]))
        n, c, h, w, _ = x.shape
        f = net(x.reshape(n * c, h, w, 3).permute(0, 3, 1, 2).float().div_(255.0))
        out.append(f.reshape(n, -1).numpy())
    return np.concatenate(out) if out else np.zeros((0, 0), np.float32)


def ridge_r2(train_x: np.ndarray, train_y: np.ndarray, test_x: np.ndarray, test_y: np.ndarray,
                   ridge: float = 1e-3) -> float:
    """R² on the test rows of a ridge regression (with bias) fitted on the train rows."""
    a = np.hstack([train_x, np.ones((len(train_x), 1))])
    w = np.linalg.solve(a.T @ a + ridge * np.eye(a.shape[1]), a.T @ train_y)
    pred = np.hstack([test_x, np.ones((len(test_x), 1))]) @ w
    ss = float(((test_y - test_y.mean()) ** 2).sum())
    return 1.0 - float(((test_y - pred) ** 2).sum()) / max(ss, 1e-12)


def pretrain_encoder(data: FrameSet, out: Path, cfg: PretrainConfig, data_file: str = "",
                     data_sha256: str = "", progress=None) -> tuple[FrameEncoder, dict]:
    """Train, freeze and write the encoder to `out`; returns it and its manifest."""
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    episodes = np.unique(data.episode)
    held = set(rng.choice(episodes, max(1, int(round(cfg.held_out * len(episodes)))), replace=False).tolist())
    test = np.flatnonzero(np.isin(data.episode, list(held)))
    train = np.flatnonzero(~np.isin(data.episode, list(held)))
    cams = data.images.shape[1]
    enc, dec = FrameEncoder(cfg.width, cfg.keypoints, cfg.pooled), _Decoder(2 * cfg.keypoints, cams)
    opt = torch.optim.Adam([*enc.parameters(), *dec.parameters()], lr=cfg.lr)
    one_hot = torch.eye(cams)

    def loss_of(rows: np.ndarray, shift: bool) -> torch.Tensor:
        x = _images(data, rows)
        if shift and cfg.shift_px:
            d = rng.integers(-cfg.shift_px, cfg.shift_px + 1, 2)
            x = shift_frames(x, np.array([d]))
        target = nn.functional.avg_pool2d(x, 2)
        cam = one_hot.repeat(len(rows), 1)
        # The decoder reads the keypoints only: pooled maps (cfg.pooled) are a read-out of the
        # same first convolution, trained by the keypoints' reconstruction, not a bypass of it.
        return nn.functional.mse_loss(dec(enc(x)[:, :2 * cfg.keypoints], cam), target)

    for epoch in range(cfg.epochs):
        order = rng.permutation(train)
        total = 0.0
        for i in range(0, len(order), cfg.batch_size):
            loss = loss_of(order[i:i + cfg.batch_size], shift=True)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += loss.item() * min(cfg.batch_size, len(order) - i)
        if progress:
            progress(epoch + 1, cfg.epochs, total / max(1, len(order)))
    enc.eval()
    with torch.no_grad():
        val = float(np.mean([float(loss_of(test[i:i + 512], shift=False)) for i in range(0, len(test), 512)]))
    feats_train, feats_test = encode_frames(enc, data.images[train]), encode_frames(enc, data.images[test])
    r2 = ridge_r2(feats_train, data.depth_m[train].astype(np.float64), feats_test,
                        data.depth_m[test].astype(np.float64))
    manifest = {"objective": "spatial autoencoder (32×32 reconstruction of DrQ-shifted frames)",
                "config": asdict(cfg), "cameras": list(CAMERAS[:cams]), "image_px": int(data.images.shape[2]),
                "features_per_camera": enc.features, "data_file": data_file, "data_sha256": data_sha256,
                "frames": int(len(data)), "episodes": int(len(episodes)),
                "metrics": {"held_out_reconstruction_mse": val, "depth_probe_r2": r2,
                            "held_out_frames": int(len(test))}}
    save_encoder(out, enc, manifest)
    return enc, manifest
