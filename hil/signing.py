"""Signed messages on the bus: every payload carries its sender's per-block Ed25519 signature,
and a receiver accepts a key's messages only from the principals allowed on it.

    principals  launcher, learner, keeper, actor:<id>, operator:<id> (and safety:<id>, the
                safety operator's credential: the only one that may clear an E-stop)
    keys        the launcher generates one Ed25519 key pair per principal at the block's
                start, in DIR/keys/ (folder 0700, private keys 0600, public.json readable);
                a process loads only its own private key and everyone's public keys
    wire        b"HS1" | u8 n | principal (n bytes) | signature (64) | payload; the
                signature covers key expression ‖ 0x00 ‖ payload, so a message cannot be
                replayed on another key

`SignedTransport` wraps any `Transport`: publish signs; a subscription verifies before the
consumer's inbox sees anything and counts what it refuses (`refused`: reason → count).
Sender identity is the signer, never a payload field. What it does not stop: a process of
the same OS user reading DIR/keys, or the replay of a whole earlier message of the same
block on the same key (sequence numbers and versions above it refuse most of those).
"""

from __future__ import annotations

import json
import os
import threading
from collections import Counter
from fnmatch import fnmatchcase
from pathlib import Path
from typing import Callable

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

__all__ = ["MAGIC", "block_principals", "key_file", "generate_block_keys", "Signer", "Verifier", "SignedTransport",
           "BusRefusal", "load_signer", "load_verifier", "PUBLIC_FILE"]

MAGIC = b"HS1"
PUBLIC_FILE = "public.json"
_SIG = 64


class BusRefusal(Exception):
    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def block_principals(actors: list[str], operators: bool = True) -> list[str]:
    out = ["launcher", "learner", "keeper", *(f"actor:{a}" for a in actors)]
    if operators:
        out += [f"operator:{a}" for a in actors] + [f"safety:{a}" for a in actors]
    return out


def key_file(folder: Path, principal: str) -> Path:
    return Path(folder) / (principal.replace(":", "-") + ".key")


def generate_block_keys(folder: Path, principals: list[str]) -> Path:
    """One Ed25519 key pair per principal; refuses a folder that already holds keys."""
    folder = Path(folder)
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    public = {}
    for p in principals:
        key = Ed25519PrivateKey.generate()
        fd = os.open(key_file(folder, p), os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(key.private_bytes_raw().hex())
        public[p] = key.public_key().public_bytes_raw().hex()
    (folder / PUBLIC_FILE).write_text(json.dumps(public, indent=1))
    return folder


class Signer:
    def __init__(self, principal: str, key: Ed25519PrivateKey) -> None:
        name = principal.encode()
        if not 0 < len(name) < 256:
            raise ValueError(f"principal {principal!r}: 1–255 bytes")
        self.principal, self._key, self._head = principal, key, MAGIC + bytes([len(name)]) + name

    def sign(self, key_expr: str, payload: bytes) -> bytes:
        return self._head + self._key.sign(key_expr.encode() + b"\0" + payload) + payload


class Verifier:
    def __init__(self, public: dict[str, Ed25519PublicKey]) -> None:
        self.public = public

    def open(self, key_expr: str, data: bytes) -> tuple[str, bytes]:
        """(principal, payload) of a signed message; BusRefusal with the reason otherwise."""
        if len(data) < len(MAGIC) + 1 + _SIG or not data.startswith(MAGIC):
            raise BusRefusal("unsigned")
        n = data[len(MAGIC)]
        start = len(MAGIC) + 1
        try:
            principal = data[start:start + n].decode()
        except UnicodeDecodeError:
            raise BusRefusal("bad_principal") from None
        sig, payload = data[start + n:start + n + _SIG], data[start + n + _SIG:]
        pub = self.public.get(principal)
        if pub is None:
            raise BusRefusal("unknown_principal")
        try:
            pub.verify(sig, key_expr.encode() + b"\0" + payload)
        except InvalidSignature:
            raise BusRefusal("bad_signature") from None
        return principal, payload


def load_signer(folder: Path, principal: str) -> Signer:
    f = key_file(folder, principal)
    try:
        raw = bytes.fromhex(f.read_text().strip())
    except (OSError, ValueError) as exc:
        raise ValueError(f"no usable key for {principal!r} in {folder}: {exc}") from None
    return Signer(principal, Ed25519PrivateKey.from_private_bytes(raw))


def load_verifier(folder: Path) -> Verifier:
    table = json.loads((Path(folder) / PUBLIC_FILE).read_text())
    return Verifier({p: Ed25519PublicKey.from_public_bytes(bytes.fromhex(h)) for p, h in table.items()})


class _VerifyingInbox:
    """Stands where the consumer's queue would: only verified, authorized payloads pass."""

    def __init__(self, owner: "SignedTransport", inbox) -> None:
        self.owner, self.inbox = owner, inbox

    def put(self, sample) -> None:
        key, data = sample
        try:
            principal, payload = self.owner.verifier.open(key, data)
            allowed = self.owner.authority(key, payload)
            if not any(fnmatchcase(principal, pattern) for pattern in allowed):
                raise BusRefusal("not_authorized")
        except BusRefusal as refusal:
            self.owner.refuse(key, refusal.reason)
            return
        self.inbox.put((key, payload))


class SignedTransport:
    """Any `Transport`, with signatures on what it sends and checks on what it receives.
    `authority(key, payload)` → the principal patterns allowed to send that message."""

    def __init__(self, inner, signer: Signer, verifier: Verifier,
                 authority: Callable[[str, bytes], tuple[str, ...]]) -> None:
        self.inner, self.signer, self.verifier, self.authority = inner, signer, verifier, authority
        self.refused: Counter = Counter()
        self._lock = threading.Lock()

    def publish(self, key: str, payload: bytes) -> None:
        self.inner.publish(key, self.signer.sign(key, payload))

    def subscribe(self, key_expr: str, inbox) -> None:
        self.inner.subscribe(key_expr, _VerifyingInbox(self, inbox))

    def refuse(self, key: str, reason: str) -> None:
        kind = key.split("/")[2] if key.count("/") >= 2 else key
        with self._lock:
            self.refused[f"{kind}:{reason}"] += 1

    def counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self.refused)

    def close(self) -> None:
        self.inner.close()
