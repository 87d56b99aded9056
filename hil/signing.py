"""Signed messages on the bus: every payload carries its sender's per-block Ed25519 signature,
and a receiver accepts a key's messages only from the principals allowed on it.

    principals  launcher, learner, keeper, actor:<id>, operator:<id> (and safety:<id>, the
                safety operator's credential: the only one that may clear an E-stop)
    keys        the launcher generates one Ed25519 key pair per principal at the block's
                start, in DIR/keys/ (folder 0700, private keys 0600, public.json readable);
                a process loads only its own private key and everyone's public keys
    wire        b"HS2" | u8 n | principal (n bytes) | envelope (32) | signature (64) | payload;
                the signature covers key expression ‖ 0x00 ‖ envelope ‖ payload, so a
                message cannot be moved to another key, run or sender; the envelope is the
                run, the sender's incarnation and its counter (`hil.freshness`)

`SignedTransport` wraps any `Transport`: publish signs; a subscription verifies before the
consumer's inbox sees anything and counts what it refuses (`refused`: "<key kind>:<reason>"
→ count). A message passes when its signature holds, its key allows the signer
(`not_authorized`), every principal its payload names is the signer (`identity_mismatch`,
`hil.identity`) and it is newer than anything taken from that sender (`replayed`). What it
does not stop: a process of the same OS user reading DIR/keys.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import threading
import time
from collections import Counter
from fnmatch import fnmatchcase
from pathlib import Path
from typing import Callable

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from hil.freshness import ENVELOPE_BYTES, Envelope, Freshness, new_incarnation, read_roster, roster_payload
from hil.identity import claimed_identity_problem

__all__ = ["MAGIC", "block_principals", "key_file", "generate_block_keys", "Signer", "Verifier", "SignedTransport",
           "BusRefusal", "load_signer", "load_verifier", "PUBLIC_FILE"]

MAGIC = b"HS2"
NO_RUN = bytes(8)  # a bus without a launcher (tests, Stage C's own bus)
ROSTER_PERIOD_S = 0.5
ROSTER_LAG_S = 1.0  # floors announced as they stood this long ago
MAX_HELD = 100_000  # messages held before the first roster; beyond it the oldest are refused
log = logging.getLogger("hil.signing")
PUBLIC_FILE = "public.json"
_SIG = 64


class BusRefusal(Exception):
    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason, self.detail = reason, detail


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
    """Signs as one principal, in one run, as one incarnation (chosen here, at process start)."""

    def __init__(self, principal: str, key: Ed25519PrivateKey, run: bytes = NO_RUN) -> None:
        name = principal.encode()
        if not 0 < len(name) < 256:
            raise ValueError(f"principal {principal!r}: 1–255 bytes")
        if len(run) != 8:
            raise ValueError("a run id is 8 bytes")
        self.principal, self._key, self._head = principal, key, MAGIC + bytes([len(name)]) + name
        self.run, self.incarnation = run, new_incarnation()
        self._counter = 0
        self._lock = threading.Lock()

    def sign(self, key_expr: str, payload: bytes) -> bytes:
        with self._lock:
            self._counter += 1
            envelope = Envelope(self.run, self.incarnation, self._counter).to_bytes()
        return self._head + envelope + self._key.sign(key_expr.encode() + b"\0" + envelope + payload) + payload


class Verifier:
    def __init__(self, public: dict[str, Ed25519PublicKey]) -> None:
        self.public = public

    def open(self, key_expr: str, data: bytes) -> tuple[str, Envelope, bytes]:
        """(principal, envelope, payload) of a signed message; BusRefusal with the reason otherwise."""
        if len(data) < len(MAGIC) + 1 + ENVELOPE_BYTES + _SIG or not data.startswith(MAGIC):
            raise BusRefusal("unsigned")
        n = data[len(MAGIC)]
        start = len(MAGIC) + 1
        try:
            principal = data[start:start + n].decode()
        except UnicodeDecodeError:
            raise BusRefusal("bad_principal") from None
        envelope = data[start + n:start + n + ENVELOPE_BYTES]
        sig = data[start + n + ENVELOPE_BYTES:start + n + ENVELOPE_BYTES + _SIG]
        payload = data[start + n + ENVELOPE_BYTES + _SIG:]
        if len(envelope) != ENVELOPE_BYTES or len(sig) != _SIG:
            raise BusRefusal("unsigned")
        pub = self.public.get(principal)
        if pub is None:
            raise BusRefusal("unknown_principal")
        try:
            pub.verify(sig, key_expr.encode() + b"\0" + envelope + payload)
        except InvalidSignature:
            raise BusRefusal("bad_signature") from None
        return principal, Envelope.from_bytes(envelope), payload


def load_signer(folder: Path, principal: str, run: bytes = NO_RUN) -> Signer:
    f = key_file(folder, principal)
    try:
        raw = bytes.fromhex(f.read_text().strip())
    except (OSError, ValueError) as exc:
        raise ValueError(f"no usable key for {principal!r} in {folder}: {exc}") from None
    return Signer(principal, Ed25519PrivateKey.from_private_bytes(raw), run)


def load_verifier(folder: Path) -> Verifier:
    table = json.loads((Path(folder) / PUBLIC_FILE).read_text())
    return Verifier({p: Ed25519PublicKey.from_public_bytes(bytes.fromhex(h)) for p, h in table.items()})


class _VerifyingInbox:
    """Stands where the consumer's queue would: only verified, authorized, fresh payloads pass."""

    def __init__(self, owner: "SignedTransport", inbox) -> None:
        self.owner, self.inbox = owner, inbox

    def put(self, sample) -> None:
        self.owner.admit(self.inbox, sample)


class _RosterInbox:
    def __init__(self, owner: "SignedTransport") -> None:
        self.owner = owner

    def put(self, sample) -> None:
        self.owner.take_roster(sample)


class SignedTransport:
    """Any `Transport`, with signatures on what it sends and checks on what it receives.
    `authority(key, payload)` → the principal patterns allowed to send that message.

    In a launched block (`roster_key` set) the launcher's transport `announces` the roster every
    `ROSTER_PERIOD_S`; every other one holds what it receives until the first roster came."""

    def __init__(self, inner, signer: Signer, verifier: Verifier,
                 authority: Callable[[str, bytes], tuple[str, ...]], roster_key: str = "",
                 announces: bool = False, launcher_lost_s: float = 60.0) -> None:
        self.inner, self.signer, self.verifier, self.authority = inner, signer, verifier, authority
        self.freshness = Freshness(signer.run)
        self.refused: Counter = Counter()
        self._lock = threading.Lock()
        self._gate = threading.Lock()
        self._held: list = []
        self._holding = bool(roster_key) and not announces
        self._closed = threading.Event()
        self.roster_key = roster_key
        self.launcher_lost_s = launcher_lost_s  # with no roster for this long, the process stops (SIGTERM to itself)
        self.last_roster = time.monotonic()
        if self._holding:
            inner.subscribe(roster_key, _RosterInbox(self))
            # The launcher's roster is its heartbeat: a process whose launcher is gone (killed on
            # another host, or the link lost) stops like one told to, instead of running on alone.
            threading.Thread(target=self._watch_launcher, name="hil-launcher-watch", daemon=True).start()
        if roster_key and announces:
            threading.Thread(target=self._announce, name="hil-roster", daemon=True).start()

    def publish(self, key: str, payload: bytes) -> None:
        self.inner.publish(key, self.signer.sign(key, payload))

    def subscribe(self, key_expr: str, inbox) -> None:
        self.inner.subscribe(key_expr, _VerifyingInbox(self, inbox))

    # -- receiving ------------------------------------------------------------------------------
    def _open(self, key: str, data: bytes) -> bytes:
        """The payload of an acceptable message; BusRefusal otherwise (freshness last, so that
        a message refused for another reason leaves the counters alone)."""
        principal, envelope, payload = self.verifier.open(key, data)
        if not any(fnmatchcase(principal, pattern) for pattern in self.authority(key, payload)):
            raise BusRefusal("not_authorized")
        problem = claimed_identity_problem(principal, key, payload)
        if problem:
            raise BusRefusal("identity_mismatch", problem)
        if self.freshness.check(principal, key, envelope):
            raise BusRefusal("replayed")
        return payload

    def _take(self, inbox, sample) -> None:
        key, data = sample
        try:
            payload = self._open(key, data)
        except BusRefusal as refusal:
            n = self.refuse(key, refusal.reason)
            if refusal.detail and (n <= 5 or n % 100 == 0):
                log.warning("refused (%d so far): %s", n, refusal.detail)
            return
        inbox.put((key, payload))

    def admit(self, inbox, sample) -> None:
        with self._gate:
            if self._holding:
                self._held.append((inbox, sample))
                if len(self._held) > MAX_HELD:
                    self.refuse(self._held.pop(0)[1][0], "unannounced")
                return
        self._take(inbox, sample)

    def take_roster(self, sample) -> None:
        key, data = sample
        try:
            table = read_roster(self._open(key, data))
        except BusRefusal as refusal:
            self.refuse(key, refusal.reason)
            return
        except (ValueError, TypeError, IndexError, KeyError):
            self.refuse(key, "bad_roster")
            return
        self.last_roster = time.monotonic()
        self.freshness.announce(table)
        while True:  # what was held, in arrival order; what comes meanwhile is held behind it
            with self._gate:
                if not self._held:
                    self._holding = False
                    return
                held, self._held = self._held, []
            for inbox, s in held:
                self._take(inbox, s)

    def _announce(self) -> None:
        """The table as it stood `ROSTER_LAG_S` ago: a floor taken at the moment of sending would
        refuse a sender's messages still in flight to a process that has just started (seen:
        keeper acks and operator messages refused at an actor's start)."""
        history: list[tuple[float, dict]] = []
        while not self._closed.wait(ROSTER_PERIOD_S):
            now = time.monotonic()
            history.append((now, self.freshness.table()))
            while len(history) > 1 and history[1][0] <= now - ROSTER_LAG_S:
                history.pop(0)
            lagged = history[0][1] if history[0][0] <= now - ROSTER_LAG_S else {}
            try:
                self.publish(self.roster_key, roster_payload(lagged))
            except Exception as exc:  # noqa: BLE001 - a thread that died would silence the roster for good
                if self._closed.is_set():
                    return  # the session closed under the thread
                log.warning("the roster was not sent (%s); trying again", exc)

    def _watch_launcher(self) -> None:
        while not self._closed.wait(1.0):
            silent = time.monotonic() - self.last_roster
            if silent > self.launcher_lost_s:
                log.error("no word from the block's launcher for %.0f s: stopping", silent)
                os.kill(os.getpid(), signal.SIGTERM)
                return

    # -- accounting -----------------------------------------------------------------------------
    def refuse(self, key: str, reason: str) -> int:
        """Count a refusal; returns how many of its kind so far."""
        kind = key.split("/")[2] if key.count("/") >= 2 else key
        with self._lock:
            self.refused[f"{kind}:{reason}"] += 1
            return self.refused[f"{kind}:{reason}"]

    def counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self.refused)

    def close(self) -> None:
        self._closed.set()
        self.inner.close()
