"""In-process bus and real zenoh sessions behind the same interface."""

import queue
import time

import pytest

from hil.transport import free_ports
from hil.config import TransportConfig
from hil.keys import Keys
from hil.transport import Bus, ZenohTransport, key_matches


def test_key_matching():
    assert key_matches("hil/b/transitions/*", "hil/b/transitions/a0")
    assert not key_matches("hil/b/transitions/*", "hil/b/transitions/a0/x")
    assert key_matches("hil/b/**", "hil/b/transitions/a0/x")
    assert not key_matches("hil/b/acks", "hil/c/acks")


def test_keys_reject_wildcards_in_names():
    with pytest.raises(ValueError):
        Keys("b").transitions("a/0")


def test_in_process_bus_delivers_to_matching_subscribers():
    bus = Bus()
    a, b = bus.transport(), bus.transport()
    inbox: queue.Queue = queue.Queue()
    b.subscribe("hil/x/health/*", inbox)
    a.publish("hil/x/health/a0", b"hi")
    a.publish("hil/x/acks", b"no")
    assert inbox.get_nowait() == ("hil/x/health/a0", b"hi")
    assert inbox.empty()
    b.close()
    a.publish("hil/x/health/a0", b"after close")
    assert inbox.empty()


def test_zenoh_peers_on_loopback_with_explicit_endpoints():
    p1, p2 = free_ports(2)
    e1, e2 = f"tcp/127.0.0.1:{p1}", f"tcp/127.0.0.1:{p2}"
    a = ZenohTransport(TransportConfig(listen=(e1,), connect=(e2,)))
    b = ZenohTransport(TransportConfig(listen=(e2,), connect=(e1,)))
    try:
        inbox: queue.Queue = queue.Queue()
        b.subscribe("hil/t/**", inbox)
        payload = bytes(range(256)) * 400  # 100 KB: the shared-memory path between local processes
        deadline = time.monotonic() + 10
        got = None
        while got is None and time.monotonic() < deadline:
            a.publish("hil/t/data", payload)
            try:
                got = inbox.get(timeout=0.2)
            except queue.Empty:
                pass
        assert got == ("hil/t/data", payload)
    finally:
        a.close()
        b.close()


def test_client_mode_needs_a_router_endpoint():
    with pytest.raises(ValueError, match="router"):
        ZenohTransport(TransportConfig(mode="client"))
