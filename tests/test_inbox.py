"""The one inbox helper: decoded in arrival order, refused payloads counted (never raised),
and garbage on the halt key is not a halt."""

from hil.codec import Rejections
from hil.inbox import HaltListener, Inbox
from hil.keys import Keys
from hil.messages import Halt, KeeperAck
from hil.transport import Bus


def test_an_inbox_decodes_in_order_and_counts_what_it_refuses():
    bus = Bus()
    rejections = Rejections("test")
    inbox = Inbox(KeeperAck.from_bytes, rejections).subscribe(bus.transport(), "hil/x/keeper")
    pub = bus.transport()
    for i in range(3):
        pub.publish("hil/x/keeper", KeeperAck({"a0": i}, 1.0).to_bytes())
    pub.publish("hil/x/keeper", b"\x00garbage")
    pub.publish("hil/x/keeper", Halt("keeper", "wrong kind").to_bytes())
    got = inbox.drain(max_items=2)
    assert [a.metered["a0"] for a in got] == [0, 1]  # max_items leaves the rest waiting
    assert [a.metered["a0"] for a in inbox.drain()] == [2]
    assert rejections.total == 2 and set(rejections.counts) == {"truncated", "kind"}
    assert inbox.drain(block_s=0.01) == []


def test_garbage_on_the_halt_key_is_refused_and_a_real_halt_is_heard():
    bus = Bus()
    keys = Keys("x")
    rejections = Rejections("test")
    halts = HaltListener(bus.transport(), keys, rejections)
    bus.transport().publish(keys.halt, b"complete")
    assert not halts.halted() and rejections.total == 1
    bus.transport().publish(keys.halt, Halt("keeper", "meter env_steps reached its limit").to_bytes())
    assert halts.halted() and halts.seen[0].by == "keeper"
