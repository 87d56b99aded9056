"""One way to read a key: subscribe, drain, decode, count what is refused.

Every process reads its keys the same way: the transport's callback only enqueues
(it runs on zenoh's thread), and the loop drains at the point of its choosing.
`Inbox` owns that queue, decodes each payload with the message type's decoder and
counts a refused payload in the process's `Rejections` without dying. `HaltListener`
is the one reader of the block's halt key: garbage on it is refused and counted, never
taken as a halt.
"""

from __future__ import annotations

import queue
from collections.abc import Callable
from typing import Generic, TypeVar

from hil.codec import CodecError, Rejections
from hil.keys import Keys
from hil.messages import Halt

__all__ = ["Inbox", "HaltListener"]

T = TypeVar("T")


class Inbox(Generic[T]):
    """A decoded queue of one message type. `put` is what the transport calls."""

    def __init__(self, decode: Callable[[bytes], T], rejections: Rejections) -> None:
        self.decode, self.rejections = decode, rejections
        self._samples: queue.Queue[tuple[str, bytes]] = queue.Queue()

    def subscribe(self, transport, key_expr: str) -> "Inbox[T]":
        transport.subscribe(key_expr, self)
        return self

    def put(self, sample: tuple[str, bytes]) -> None:
        """(key, payload) from the transport (any thread)."""
        self._samples.put(sample)

    def empty(self) -> bool:
        return self._samples.empty()

    def drain_keyed(self, block_s: float = 0.0, max_items: int | None = None) -> list[tuple[str, T]]:
        """Every waiting message as (key, message), waiting up to `block_s` for the first."""
        out: list[tuple[str, T]] = []
        taken = 0
        while max_items is None or taken < max_items:
            try:
                key, payload = (self._samples.get(timeout=block_s) if block_s > 0 and taken == 0
                                else self._samples.get_nowait())
            except queue.Empty:
                break
            taken += 1
            try:
                out.append((key, self.decode(payload)))
            except CodecError as exc:
                self.rejections.add(key, exc)
        return out

    def drain(self, block_s: float = 0.0, max_items: int | None = None) -> list[T]:
        return [msg for _, msg in self.drain_keyed(block_s, max_items)]


class HaltListener:
    """The block's halt key: `poll()` returns the valid halts that arrived since the last call."""

    def __init__(self, transport, keys: Keys, rejections: Rejections) -> None:
        self.inbox: Inbox[Halt] = Inbox(Halt.from_bytes, rejections).subscribe(transport, keys.halt)
        self.seen: list[Halt] = []

    def poll(self) -> list[Halt]:
        new = self.inbox.drain()
        self.seen.extend(new)
        return new

    def halted(self) -> bool:
        """True once any valid halt has arrived (keeper's or launcher's)."""
        self.poll()
        return bool(self.seen)
