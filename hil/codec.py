"""Wire format: one safetensors blob per message, metadata as JSON. No pickle anywhere.

A message is a safetensors file whose string metadata holds
`{"schema": "hil", "version": "<SCHEMA_VERSION>", "kind": "<kind>", "meta": "<json>"}`
and whose tensors are the payload. `decode` checks size, schema, version, kind,
the JSON, and every tensor's dtype and shape against a `MessageSpec` before any
value is used; anything else raises `CodecError`. safetensors only ever parses a
JSON header and copies bytes, so a hostile payload cannot run code.
"""

from __future__ import annotations

import json
import logging
import struct
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import safetensors.numpy as stnp

__all__ = ["SCHEMA_VERSION", "CodecError", "TensorSpec", "MessageSpec", "Message", "encode", "decode", "Rejections",
           "safetensors_metadata"]

SCHEMA_VERSION = 1
_MAX_HEADER = 1 << 20
log = logging.getLogger("hil.codec")


class CodecError(ValueError):
    """A payload that is not a valid message of the expected kind."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclass(frozen=True)
class TensorSpec:
    """dtype name and shape; a str dimension is symbolic and must agree across tensors."""

    dtype: str
    shape: tuple[int | str, ...]


@dataclass(frozen=True)
class MessageSpec:
    kind: str
    tensors: dict[str, TensorSpec] | None  # None: any names, all of `free_dtype` (e.g. weights)
    meta_keys: tuple[str, ...] = ()
    dim_limits: dict[str, int] = field(default_factory=dict)  # symbolic dim → max size
    free_dtype: str = "float32"


@dataclass(frozen=True)
class Message:
    kind: str
    meta: dict[str, Any]
    tensors: dict[str, np.ndarray]


def encode(kind: str, meta: dict[str, Any], tensors: dict[str, np.ndarray] | None = None) -> bytes:
    arrays = {k: np.ascontiguousarray(v) for k, v in (tensors or {}).items()}
    header = {"schema": "hil", "version": str(SCHEMA_VERSION), "kind": kind, "meta": json.dumps(meta)}
    return stnp.save(arrays, metadata=header)


def _header(payload: bytes) -> dict[str, Any]:
    """The JSON header of a safetensors blob, bounds-checked before it is parsed."""
    if len(payload) < 8:
        raise CodecError("truncated", f"{len(payload)} bytes")
    (header_len,) = struct.unpack("<Q", payload[:8])
    if header_len > _MAX_HEADER or 8 + header_len > len(payload):
        raise CodecError("truncated", f"header of {header_len} bytes in a {len(payload)}-byte payload")
    try:
        header = json.loads(payload[8 : 8 + header_len])
    except Exception as exc:
        raise CodecError("malformed", f"{type(exc).__name__}: {exc}") from None
    if not isinstance(header, dict):
        raise CodecError("malformed", "the header is not a JSON object")
    return header


def safetensors_metadata(data: bytes) -> dict[str, str]:
    """The string metadata of a safetensors file (policy, state, replay segment, frame set, classifier)."""
    return _header(data).get("__metadata__") or {}


def decode(payload: bytes, spec: MessageSpec, max_bytes: int = 64 << 20) -> Message:
    """Validate and decode; raises CodecError with a short reason on any mismatch."""
    if len(payload) > max_bytes:
        raise CodecError("oversized", f"{len(payload)} bytes > {max_bytes}")
    header = _header(payload)
    try:
        tensors = stnp.load(payload)
    except Exception as exc:  # safetensors raises its own error type for malformed input
        raise CodecError("malformed", f"{type(exc).__name__}: {exc}") from None
    info = header.get("__metadata__") or {}
    if info.get("schema") != "hil":
        raise CodecError("not-hil", f"schema {info.get('schema')!r}")
    if info.get("version") != str(SCHEMA_VERSION):
        raise CodecError("version", f"schema version {info.get('version')!r}, expected {SCHEMA_VERSION}")
    if info.get("kind") != spec.kind:
        raise CodecError("kind", f"{info.get('kind')!r}, expected {spec.kind!r}")
    try:
        meta = json.loads(info.get("meta", "{}"))
    except json.JSONDecodeError as exc:
        raise CodecError("malformed", f"meta is not JSON: {exc}") from None
    if not isinstance(meta, dict) or any(k not in meta for k in spec.meta_keys):
        raise CodecError("meta", f"missing keys {[k for k in spec.meta_keys if k not in meta]}")
    if spec.tensors is None:
        for name, arr in tensors.items():
            if arr.dtype != np.dtype(spec.free_dtype):
                raise CodecError("dtype", f"{name}: {arr.dtype}, expected {spec.free_dtype}")
        return Message(spec.kind, meta, tensors)
    if set(tensors) != set(spec.tensors):
        raise CodecError("tensors", f"got {sorted(tensors)}, expected {sorted(spec.tensors)}")
    dims: dict[str, int] = {}
    for name, ts in spec.tensors.items():
        arr = tensors[name]
        if arr.dtype != np.dtype(ts.dtype):
            raise CodecError("dtype", f"{name}: {arr.dtype}, expected {ts.dtype}")
        if arr.ndim != len(ts.shape):
            raise CodecError("shape", f"{name}: {arr.shape}, expected rank {len(ts.shape)}")
        for got, want in zip(arr.shape, ts.shape):
            if isinstance(want, str):
                if dims.setdefault(want, got) != got:
                    raise CodecError("shape", f"{name}: dim {want}={got} disagrees with {dims[want]}")
                if got > spec.dim_limits.get(want, 1 << 31):
                    raise CodecError("oversized", f"{name}: dim {want}={got} > {spec.dim_limits[want]}")
            elif got != want:
                raise CodecError("shape", f"{name}: {arr.shape}, expected {ts.shape}")
    return Message(spec.kind, meta, tensors)


class Rejections:
    """Counts and logs rejected messages by reason; the process keeps running."""

    def __init__(self, who: str) -> None:
        self.who = who
        self.counts: Counter[str] = Counter()

    def add(self, key: str, err: Exception) -> None:
        reason = getattr(err, "reason", type(err).__name__)
        self.counts[reason] += 1
        if self.counts[reason] <= 5 or self.counts[reason] % 100 == 0:
            log.warning("%s rejected a message on %s (%s, %d so far): %s", self.who, key, reason,
                        self.counts[reason], err)

    @property
    def total(self) -> int:
        return sum(self.counts.values())
