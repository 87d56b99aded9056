"""A small learned head per camera between the frozen encoder's features and the MLP.

HIL-SERL puts a learned embedding, a dense layer, a LayerNorm and a tanh on each camera's
frozen ResNet features before the policy's and the critic's MLPs. Here the frozen encoder
gives F keypoint features per camera (`hil.vision`); `CameraHeads` maps each camera's F
floats through its own Linear(F, O) → LayerNorm(O) → tanh, and passes the non-image head
(proprioception, residual extras, clock) through untouched:

    (…, head + C·F)  →  (…, head + C·O)

With `members` = E the heads are per critic-ensemble member and the input has a leading
(E, …) axis, like `EnsembleCritic`'s batched matmuls; a member subset picks its heads. Only
these heads learn: the encoder under them stays frozen (the critic's and the actor's heads
are their own, so no actor gradient reaches a critic's head).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

__all__ = ["CameraLayout", "CameraHeads"]


@dataclass(frozen=True)
class CameraLayout:
    """Where the image features sit in a policy observation, and each camera's head size."""

    head: int  # leading non-image floats
    cameras: int
    features: int  # F per camera (the frozen encoder's)
    out: int  # O per camera after its learned head

    def __post_init__(self) -> None:
        if min(self.cameras, self.features, self.out) < 1 or self.head < 0:
            raise ValueError(f"implausible camera layout {self}")

    @property
    def in_dim(self) -> int:
        return self.head + self.cameras * self.features

    @property
    def out_dim(self) -> int:
        return self.head + self.cameras * self.out

    def to_dict(self) -> dict[str, int]:
        return {"head": self.head, "cameras": self.cameras, "features": self.features, "out": self.out}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "CameraLayout":
        return cls(int(d["head"]), int(d["cameras"]), int(d["features"]), int(d["out"]))


class CameraHeads(nn.Module):
    def __init__(self, layout: CameraLayout, members: int | None = None) -> None:
        super().__init__()
        self.layout, self.members = layout, members
        lead = () if members is None else (members,)
        c, f, o = layout.cameras, layout.features, layout.out
        # All cameras' heads as one block-diagonal (C·F, C·O) matrix: one matmul instead of C (or
        # an einsum's copies); the mask keeps every off-diagonal block, and its gradient, at zero.
        mask = torch.block_diag(*[torch.ones(f, o, device="cpu")] * c)  # real even when built on meta
        bound = 1 / f ** 0.5  # nn.Linear's default init, per camera (and member)
        w = torch.empty(*lead, c * f, c * o).uniform_(-bound, bound)
        self.weight = nn.Parameter(w * mask.to(w.device))
        self.register_buffer("mask", mask, persistent=False)
        self.bias = nn.Parameter(torch.empty(*lead, 1, c * o).uniform_(-bound, bound))
        self.ln_scale = nn.Parameter(torch.ones(*lead, 1, c, o))
        self.ln_shift = nn.Parameter(torch.zeros(*lead, 1, c, o))

    def camera_weight(self, camera: int) -> torch.Tensor:
        """(…, F, O): one camera's head (its diagonal block)."""
        f, o = self.layout.features, self.layout.out
        return self.weight[..., camera * f:(camera + 1) * f, camera * o:(camera + 1) * o]

    def forward(self, x: torch.Tensor, members: torch.Tensor | None = None) -> torch.Tensor:
        """x (B, head + C·F), or (M, B, …) with members → (…, head + C·O)."""
        lay = self.layout
        head, img = x[..., :lay.head], x[..., lay.head:]
        pick = (lambda p: p) if members is None else (lambda p: p[members])  # noqa: E731
        matmul = torch.addmm if self.members is None else torch.baddbmm
        y = matmul(pick(self.bias), img, pick(self.weight) * self.mask).unflatten(-1, (lay.cameras, lay.out))
        y = torch.tanh(torch.addcmul(pick(self.ln_shift), nn.functional.layer_norm(y, y.shape[-1:]), pick(self.ln_scale)))
        return torch.cat([head, y.flatten(-2)], -1)
