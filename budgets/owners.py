"""Owners' signatures and the local card registry.

An owner signs a document's content hash (a card's `card_hash`, a trial card's body) with
their own Ed25519 key: the signature names the owner's role and name, the key, the time and
what was signed, so a changed document needs new signatures.

    keys      `hil card keygen --owner ROLE` makes a key pair in the user's data folder
              (`$HIL_DATA_DIR`, default ~/.local/share/hil: keys/ROLE-<fingerprint>.key, 0600)
              and registers its public half in owner-keys.json there: the keys this machine
              trusts, per role. The shipped cards are signed by DEMO keys (budgets/cards/
              demo-keys/): their private halves ship too, so they prove nothing about a
              person; every signature made with one says "demo key", and `HIL_TRUST_DEMO_KEYS=0`
              stops trusting them.
    registry  card-registry.jsonl in the data folder, append-only: each block's card (id,
              version, hash, signers) when it starts and its verdict when it ends, so a report
              can list the earlier versions of its card that already had blocks.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

__all__ = ["OwnerSignature", "OWNER_ROLES", "DEMO_KEYS", "data_dir", "trusted_keys", "keygen", "owner_key",
           "sign_digest", "check_signature", "describe", "registry_append", "registry_rows", "earlier_versions"]

OWNER_ROLES = ("task", "safety", "learning", "reset", "stop")
DEMO_KEYS = Path(__file__).parent / "cards" / "demo-keys"
REGISTRY = "card-registry.jsonl"


@dataclass(frozen=True)
class OwnerSignature:
    """One owner's signature over a document's content hash."""

    role: str = ""  # task | safety | learning | reset | stop (a trial review: the reviewer's role)
    name: str = ""  # the owner as the document names them
    key: str = ""  # the Ed25519 public key (hex)
    signed_at: str = ""  # UTC, ISO 8601
    signs: str = ""  # the content hash signed (sha256 hex)
    signature: str = ""  # hex


def data_dir() -> Path:
    return Path(os.environ.get("HIL_DATA_DIR") or Path.home() / ".local" / "share" / "hil")


def _fingerprint(public_hex: str) -> str:
    return hashlib.sha256(bytes.fromhex(public_hex)).hexdigest()[:16]


def trusted_keys() -> dict[str, dict]:
    """public key hex → {"role", "name", "demo"}: the demo keys (unless HIL_TRUST_DEMO_KEYS=0) and
    the keys registered in the data folder."""
    out = {}
    demo = DEMO_KEYS / "public.json"
    if os.environ.get("HIL_TRUST_DEMO_KEYS", "1") != "0" and demo.is_file():
        out.update({k: {**v, "demo": True} for k, v in json.loads(demo.read_text()).items()})
    mine = data_dir() / "owner-keys.json"
    if mine.is_file():
        out.update({k: {**v, "demo": False} for k, v in json.loads(mine.read_text()).items()})
    return out


def keygen(role: str, name: str) -> Path:
    """A new key pair for `role` in the data folder; its public half becomes trusted for that role."""
    if role not in OWNER_ROLES:
        raise ValueError(f"unknown owner role {role!r} (one of {', '.join(OWNER_ROLES)})")
    key = Ed25519PrivateKey.generate()
    public = key.public_key().public_bytes_raw().hex()
    folder = data_dir() / "keys"
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    path = folder / f"{role}-{_fingerprint(public)}.key"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(key.private_bytes_raw().hex())
    registered = data_dir() / "owner-keys.json"
    keys = json.loads(registered.read_text()) if registered.is_file() else {}
    keys[public] = {"role": role, "name": name, "created": _now()}
    registered.write_text(json.dumps(keys, indent=1))
    return path


def owner_key(role: str, key_file: Path | None = None, demo: bool = False) -> Ed25519PrivateKey:
    """The private key to sign with: a file, the demo key of `role`, or this user's newest key for it."""
    if key_file is None:
        if demo:
            key_file = DEMO_KEYS / f"{role}.key"
        else:
            mine = sorted((data_dir() / "keys").glob(f"{role}-*.key"), key=lambda p: p.stat().st_mtime)
            if not mine:
                raise ValueError(f"no key for the {role} owner in {data_dir() / 'keys'}: make one with "
                                 f"`hil card keygen --owner {role} --name NAME` (or sign with --demo in simulation)")
            key_file = mine[-1]
    try:
        return Ed25519PrivateKey.from_private_bytes(bytes.fromhex(Path(key_file).read_text().strip()))
    except (OSError, ValueError) as exc:
        raise ValueError(f"{key_file}: not an Ed25519 private key ({exc})") from exc


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def _message(purpose: str, s: OwnerSignature) -> bytes:
    return "\0".join(("hil-owner-signature-1", purpose, s.signs, s.role, s.name, s.signed_at)).encode()


def sign_digest(purpose: str, digest: str, role: str, name: str, key: Ed25519PrivateKey) -> OwnerSignature:
    unsigned = OwnerSignature(role, name, key.public_key().public_bytes_raw().hex(), _now(), digest, "")
    return OwnerSignature(**{**asdict(unsigned), "signature": key.sign(_message(purpose, unsigned)).hex()})


def check_signature(purpose: str, digest: str, s: OwnerSignature, role: str, name: str) -> str:
    """"" when `s` is a valid signature of `digest` by a key trusted for `role`, naming `name`;
    otherwise why not, in a few words."""
    if s.signs != digest:
        return "signs an earlier version of the content (the hash differs): sign it again"
    if s.role != role or s.name != name:
        return f"names {s.role} {s.name!r}, the document names {role} {name!r}"
    trusted = trusted_keys().get(s.key)
    if trusted is None:
        return f"key {_fingerprint(s.key) if s.key else '—'} is not trusted on this machine"
    if trusted["role"] != role:
        return f"key {_fingerprint(s.key)} is trusted for the {trusted['role']} owner, not {role}"
    try:
        Ed25519PublicKey.from_public_bytes(bytes.fromhex(s.key)).verify(bytes.fromhex(s.signature), _message(purpose, s))
    except (InvalidSignature, ValueError):
        return "the signature does not verify"
    return ""


def describe(s: OwnerSignature) -> str:
    demo = trusted_keys().get(s.key, {}).get("demo")
    return f"{s.role}: {s.name} (key {_fingerprint(s.key)}{', demo key' if demo else ''}) at {s.signed_at}"


# -- the registry -----------------------------------------------------------------------------------
def registry_append(row: dict) -> None:
    """One line, appended (never rewritten); `at` is added."""
    path = data_dir() / REGISTRY
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as f:
        f.write(json.dumps({**row, "at": _now()}, sort_keys=True) + "\n")


def registry_rows() -> list[dict]:
    path = data_dir() / REGISTRY
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # a torn last line from a killed writer
    return rows


def earlier_versions(card_id: str, sha256: str) -> list[dict]:
    """Other versions (hashes) of the card `card_id` that had blocks here: version, hash, first
    block's time, and each block with its verdict (or "no verdict" where it never reported)."""
    versions: dict[str, dict] = {}
    verdicts = {(r["sha256"], r["block_dir"]): r["verdict"] for r in registry_rows() if r.get("event") == "verdict"}
    for r in registry_rows():
        if r.get("event") != "block" or r.get("card_id") != card_id or r.get("sha256") == sha256:
            continue
        v = versions.setdefault(r["sha256"], {"version": r["version"], "sha256": r["sha256"], "first": r["at"],
                                              "blocks": []})
        v["blocks"].append({"block_dir": r["block_dir"], "at": r["at"],
                            "verdict": verdicts.get((r["sha256"], r["block_dir"]), "no verdict")})
    return sorted(versions.values(), key=lambda v: v["first"])
