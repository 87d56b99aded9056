"""The transport role: publish bytes on a key, subscribe a key expression into a queue.

Two implementations with one interface, so the same components run inside one
pytest process (`InProcessTransport`) and across processes (`ZenohTransport`).
Subscribers never run component code on the transport's thread: samples go into a
`queue.Queue` that the owning loop drains at a point it chooses.
"""

from __future__ import annotations

import json
import queue
import re
import socket
import threading
from pathlib import Path
from typing import Protocol

from hil.config import TransportConfig

__all__ = ["Transport", "Sample", "ZenohTransport", "InProcessTransport", "Bus", "open_transport", "bus_refusals",
           "key_matches",
           "free_ports", "loopback_endpoints"]

Sample = tuple[str, bytes]  # (key, payload)


class Transport(Protocol):
    def publish(self, key: str, payload: bytes) -> None: ...

    def subscribe(self, key_expr: str, inbox: "queue.Queue[Sample]") -> None: ...

    def close(self) -> None: ...


def key_matches(expr: str, key: str) -> bool:
    """zenoh-style match: `*` is one chunk, `**` any number of chunks."""
    pattern = "/".join(".*" if c == "**" else "[^/]+" if c == "*" else re.escape(c) for c in expr.split("/"))
    return re.fullmatch(pattern, key) is not None


class ZenohTransport:
    """A zenoh session from `TransportConfig` (peer on loopback by default, or client of a router)."""

    def __init__(self, cfg: TransportConfig, principal: str = "") -> None:
        import zenoh

        if cfg.mode not in ("peer", "client", "router"):
            raise ValueError(f"transport mode must be 'peer', 'client' or 'router', got {cfg.mode!r}")
        if cfg.low_latency and not cfg.shared_memory:
            raise ValueError("transport.low_latency needs transport.shared_memory: the lowlatency transport does not "
                             "fragment, so checkpoints over 64 KB would be dropped on TCP (measured)")
        if cfg.mode == "client" and not cfg.connect:
            raise ValueError("client mode needs transport.connect = [router endpoint]")
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(cfg.mode))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
        if cfg.listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
        conf.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
        conf.insert_json5("transport/shared_memory/enabled", json.dumps(cfg.shared_memory))
        if cfg.low_latency:  # zenoh requires QoS off for the lowlatency transport
            conf.insert_json5("transport/unicast/lowlatency", "true")
            conf.insert_json5("transport/unicast/qos/enabled", "false")
        if cfg.keyring and principal:  # the block's zenoh users and ACL (hil.zenoh_auth)
            from hil.zenoh_auth import USERS_FILE, session_settings

            if (Path(cfg.keyring) / USERS_FILE).is_file():
                # The router (the launcher's session) checks every client's user and applies the ACL;
                # a client only presents its own user (zenoh knows a link's user on the accepting side).
                for path, value in session_settings(Path(cfg.keyring), principal, cfg.block,
                                                    accepting=cfg.mode == "router").items():
                    conf.insert_json5(path, json.dumps(value))
        self._zenoh = zenoh
        self._session = zenoh.open(conf)
        self._publishers: dict[str, object] = {}
        self._subscribers: list[object] = []
        self._lock = threading.Lock()

    def publish(self, key: str, payload: bytes) -> None:
        with self._lock:
            pub = self._publishers.get(key)
            if pub is None:
                # BLOCK: the default DROP loses samples under load (seen in DEPENDENCY-FACTS).
                pub = self._session.declare_publisher(
                    key, congestion_control=self._zenoh.CongestionControl.BLOCK, express=True
                )
                self._publishers[key] = pub
        pub.put(payload)

    def subscribe(self, key_expr: str, inbox: "queue.Queue[Sample]") -> None:
        def on_sample(sample) -> None:
            inbox.put((str(sample.key_expr), sample.payload.to_bytes()))

        self._subscribers.append(self._session.declare_subscriber(key_expr, on_sample))

    def close(self) -> None:
        for sub in self._subscribers:
            try:
                sub.undeclare()
            except Exception:
                pass
        self._subscribers.clear()
        self._session.close()  # without close() a callback subscriber hangs interpreter exit


class Bus:
    """The in-process 'network': transports created on one bus see each other's messages."""

    def __init__(self) -> None:
        self._subs: list[tuple[str, queue.Queue]] = []
        self._lock = threading.Lock()

    def transport(self) -> "InProcessTransport":
        return InProcessTransport(self)

    def _deliver(self, key: str, payload: bytes) -> None:
        with self._lock:
            targets = [q for expr, q in self._subs if key_matches(expr, key)]
        for q in targets:
            q.put((key, payload))


class InProcessTransport:
    def __init__(self, bus: Bus) -> None:
        self._bus = bus
        self._mine: list[tuple[str, queue.Queue]] = []

    def publish(self, key: str, payload: bytes) -> None:
        self._bus._deliver(key, bytes(payload))

    def subscribe(self, key_expr: str, inbox: "queue.Queue[Sample]") -> None:
        entry = (key_expr, inbox)
        self._mine.append(entry)
        with self._bus._lock:
            self._bus._subs.append(entry)

    def close(self) -> None:
        with self._bus._lock:
            for entry in self._mine:
                if entry in self._bus._subs:
                    self._bus._subs.remove(entry)
        self._mine.clear()


def open_transport(cfg: TransportConfig, bus: Bus | None = None, principal: str = "") -> Transport:
    """In-process when a bus is given (tests), zenoh otherwise; signed (`hil.signing`) when the
    block has a keyring (`transport.keyring`, set by the launcher) and the caller names its principal."""
    if cfg.run and not re.fullmatch(r"[0-9a-f]{16}", cfg.run):
        raise ValueError(f"transport.run must be 16 hex digits (the launcher's run id), got {cfg.run!r}")
    inner = bus.transport() if bus is not None else ZenohTransport(cfg, principal)
    if not cfg.keyring or not principal:
        return inner
    from hil.keys import Keys
    from hil.signing import NO_RUN, SignedTransport, load_signer, load_verifier

    try:
        run = bytes.fromhex(cfg.run) if cfg.run else NO_RUN
        return SignedTransport(inner, load_signer(cfg.keyring, principal, run), load_verifier(cfg.keyring),
                               Keys(cfg.block).senders, roster_key=Keys(cfg.block).roster if cfg.run else "",
                               announces=principal == "launcher", launcher_lost_s=cfg.launcher_lost_s)
    except BaseException:
        inner.close()
        raise


def bus_refusals(transport) -> dict[str, int]:
    """What a signed transport refused ("<key kind>:<reason>" → count); {} for an unsigned one."""
    counts = getattr(transport, "counts", None)
    return counts() if callable(counts) else {}


def free_ports(n: int) -> list[int]:
    """n distinct free TCP ports on loopback (held open together, then released)."""
    socks, ports = [], []
    for _ in range(n):
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        socks.append(s)
        ports.append(s.getsockname()[1])
    for s in socks:
        s.close()
    return ports


def loopback_endpoints(ports: list[int]) -> list[str]:
    return [f"tcp/127.0.0.1:{p}" for p in ports]
