"""The chunk policy's forward pass for one observation, outside torch, for the executor.

At one observation per call the transformer's cost is per-operator overhead, not arithmetic
(~0.4 M multiply-adds): a frozen TorchScript trace of `ChunkPolicyNet` took ~0.7–1 ms a
call on an AVX2 host, and every rollout over an ACT base (the tuning arm alone runs
hundreds of episodes) paid it at every step. Here the same eval-mode computation runs with
everything that does not depend on the observation done once, when the weights are read:

- each LayerNorm's gain and bias, and attention's 1/√e, are folded into the projection that
  follows it, so a norm costs its mean and variance only;
- the first decoder layer's self-attention reads only the learned queries: its output, and
  the queries of its cross-attention, are constants;
- both layers' cross-attention keys and values come from one product with the memory.

The rest runs in one call of the compiled kernel `hil/chunk_kernel.c` where the host has a C
compiler (`hil.chunk_native`), else as a few dozen numpy operations (`numpy_forward`).

The layers are torch's `nn.TransformerDecoderLayer` with `norm_first=True`, ReLU and no
final norm: x ← x + SA(LN₁ x); x ← x + MHA(LN₂ x, memory); x ← x + FF(LN₃ x). Both paths
agree with the torch module to float32 rounding (tests/test_act.py).
"""

from __future__ import annotations

import ctypes

import numpy as np

__all__ = ["ChunkInference"]

_LN_EPS = 1e-5  # torch's LayerNorm default, as ChunkPolicyNet builds its layers
_sum = np.add.reduce  # the ufunc itself: ndarray.mean/max add microseconds of Python per call
_max = np.maximum.reduce


def _fold(norm_w: np.ndarray, norm_b: np.ndarray, w: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A LayerNorm's affine part folded into the linear map y = x·w + b that follows it (w: (d, out))."""
    return (norm_w[:, None] * w).astype(np.float32), (norm_b @ w + b).astype(np.float32)


class ChunkInference:
    """One observation (D,) → its chunk (K, A) float32, from a `ChunkPolicyNet`'s weights (a
    snapshot: build a new one after training changes them)."""

    def __init__(self, net, native: bool = True) -> None:
        w = {k: v.detach().cpu().numpy().astype(np.float64) for k, v in net.state_dict().items()}
        d, h = net.d_model, net.heads
        self.d, self.heads, self.m = d, h, net.memory_tokens
        self.inv_d = np.float32(1.0 / d)
        self.symlog = np.float32(net.symlog)
        self.mean, self.inv_std = w["obs_mean"].astype(np.float32), (1.0 / w["obs_std"]).astype(np.float32)
        f32 = lambda a: np.ascontiguousarray(a, np.float32)  # noqa: E731
        self.enc = (f32(w["encode.0.weight"].T), f32(w["encode.0.bias"]), f32(w["encode.3.weight"].T),
                    f32(w["encode.3.bias"]))
        self.head = (f32(w["head.weight"].T), f32(w["head.bias"]))
        scale = np.concatenate([np.full(d, 1.0 / np.sqrt(d // h)), np.ones(2 * d)])  # 1/√e on the queries
        self.layers, kv_w, kv_b = [], [], []
        for i in range(net.layers):
            p = lambda name: w[f"decoder.layers.{i}.{name}"]  # noqa: E731
            qkv = _fold(p("norm1.weight"), p("norm1.bias"), p("self_attn.in_proj_weight").T * scale,
                        p("self_attn.in_proj_bias") * scale)
            ca_w, ca_b = p("multihead_attn.in_proj_weight").T, p("multihead_attn.in_proj_bias")
            q = _fold(p("norm2.weight"), p("norm2.bias"), ca_w[:, :d] * scale[0], ca_b[:d] * scale[0])
            kv_w.append(ca_w[:, d:])
            kv_b.append(ca_b[d:])
            ff1 = _fold(p("norm3.weight"), p("norm3.bias"), p("linear1.weight").T, p("linear1.bias"))
            self.layers.append({
                "qkv": qkv, "sa_out": (f32(p("self_attn.out_proj.weight").T), f32(p("self_attn.out_proj.bias"))),
                "q": q, "ca_out": (f32(p("multihead_attn.out_proj.weight").T), f32(p("multihead_attn.out_proj.bias"))),
                "ff1": ff1, "ff2": (f32(p("linear2.weight").T), f32(p("linear2.bias"))),
            })
        self.kv = (f32(np.concatenate(kv_w, 1)), f32(np.concatenate(kv_b)))  # (d, layers·2d)
        first = self.layers[0]
        x = f32(w["queries"])
        q, k, v = self._split_qkv(self._normed(x, first["qkv"]))
        self._x0 = x + self._attend(q, k, v, first["sa_out"])  # observation-independent (K, d)
        q0 = self._normed(self._x0, first["q"])
        self._q0 = self._split(q0)
        self.chunk, self.act_dim = int(x.shape[0]), int(self.head[0].shape[1])
        self.native = _native_forward(self, f32(q0), net.layers) if native else None

    @property
    def backend(self) -> str:
        return "C kernel" if self.native is not None else "numpy"

    def _normed(self, x: np.ndarray, proj: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        """LN(x)·w + b with LN's affine part already in (w, b): x (T, d)."""
        c = x - _sum(x, -1, keepdims=True) * self.inv_d
        r = 1.0 / np.sqrt(_sum(c * c, -1, keepdims=True) * self.inv_d + np.float32(_LN_EPS))
        return (c @ proj[0]) * r + proj[1]

    def _split(self, x: np.ndarray) -> np.ndarray:
        """(T, n·d) → (n·heads, T, e): heads of each of n projections, in order."""
        t = x.shape[0]
        return x.reshape(t, -1, self.d // self.heads).transpose(1, 0, 2)

    def _split_qkv(self, x: np.ndarray):
        s = self._split(x)
        return s[:self.heads], s[self.heads:2 * self.heads], s[2 * self.heads:]

    def _attend(self, q, k, v, out) -> np.ndarray:
        """Heads q (h, T, e) over keys k and values v (h, S, e), projected out: (T, d)."""
        s = q @ k.transpose(0, 2, 1)
        e = np.exp(s - _max(s, -1, keepdims=True))
        a = (e / _sum(e, -1, keepdims=True)) @ v
        return a.transpose(1, 0, 2).reshape(q.shape[1], self.d) @ out[0] + out[1]

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        if np.shape(obs) != self.mean.shape:  # the kernel reads exactly D floats: never fewer
            raise ValueError(f"observation of shape {np.shape(obs)}, the chunk policy reads {self.mean.shape}")
        return self.native(obs) if self.native is not None else self.numpy_forward(obs)

    def numpy_forward(self, obs: np.ndarray) -> np.ndarray:
        z = (np.asarray(obs, np.float32) - self.mean) * self.inv_std
        z = np.sign(z) * np.log1p(np.abs(z) * self.symlog) if self.symlog > 0 else np.clip(z, -10.0, 10.0)
        w1, b1, w2, b2 = self.enc
        memory = (np.maximum(z @ w1 + b1, 0.0) @ w2 + b2).reshape(self.m, self.d)
        kv = self._split(memory @ self.kv[0] + self.kv[1])  # (layers·2·heads, M, e)
        x, h = self._x0, self.heads
        for i, layer in enumerate(self.layers):
            if i > 0:
                q, k, v = self._split_qkv(self._normed(x, layer["qkv"]))
                x = x + self._attend(q, k, v, layer["sa_out"])
            q = self._q0 if i == 0 else self._split(self._normed(x, layer["q"]))
            x = x + self._attend(q, kv[2 * i * h:(2 * i + 1) * h], kv[(2 * i + 1) * h:(2 * i + 2) * h], layer["ca_out"])
            x = x + np.maximum(self._normed(x, layer["ff1"]), 0.0) @ layer["ff2"][0] + layer["ff2"][1]
        return np.tanh(x @ self.head[0] + self.head[1])


def _native_forward(inf: ChunkInference, q0: np.ndarray, layers: int) -> "_NativeForward | None":
    """The kernel's forward over `inf`'s weights, or None where the kernel is not built."""
    from hil.chunk_native import load_kernel

    lib = load_kernel()
    return _NativeForward(lib, inf, q0, layers) if lib is not None else None


class _NativeForward:
    """The same forward pass through `hil/chunk_kernel.c` (`hil.chunk_native`): the weights
    above, packed once as contiguous float32 arrays the kernel reads in place. The caller
    checks the observation's shape."""

    def __init__(self, lib, inf: ChunkInference, q0: np.ndarray, layers: int) -> None:
        self.lib = lib
        arrays = [inf.mean, inf.inv_std, *inf.enc, *inf.kv, inf._x0, q0, *inf.head]
        for layer in inf.layers:
            for key in ("qkv", "sa_out", "q", "ca_out", "ff1", "ff2"):
                arrays += list(layer[key])
        self.arrays = [np.ascontiguousarray(a, np.float32) for a in arrays]  # kept: the kernel reads them
        self.pointers = np.array([a.ctypes.data for a in self.arrays], np.uintp)  # float* [], in the kernel's order
        ff = int(inf.layers[0]["ff1"][0].shape[1])
        self.dims = np.array([inf.mean.shape[0], inf.d, inf.heads, inf.m, inf.chunk, inf.act_dim, layers, ff,
                              int(inf.symlog > 0)], np.int32)
        self.scratch = np.zeros(lib.chunk_scratch_floats(self.dims.ctypes.data), np.float32)
        self.args = (self.pointers.ctypes.data, self.dims.ctypes.data, ctypes.c_float(float(inf.symlog)),
                     self.scratch.ctypes.data)
        self.shape = (inf.chunk, inf.act_dim)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray(obs, np.float32)
        out = np.empty(self.shape, np.float32)
        self.lib.chunk_forward(x.ctypes.data, *self.args, out.ctypes.data)
        return out
