"""Checkpoint hot-swap: newest only, at a step boundary; older, repeated and malformed ones counted."""

import numpy as np

from hil.actors.slot import PolicySlot
from hil.messages import CheckpointMessage
from hil.policy import PolicyNet


def _msg(version, hidden=(8, 8)):
    net = PolicyNet(25, 4, hidden)
    return CheckpointMessage(version, net.architecture(), net.weights()).to_bytes()


def test_newest_wins_and_stale_ones_are_counted():
    slot = PolicySlot(25, 4, 1 << 20)
    for v in (2, 1, 3):
        slot.inbox.put(("k", _msg(v)))
    assert slot.swap_if_newer() and slot.version == 3
    assert slot.stale == 1  # v1 arrived after v2 was waiting
    slot.inbox.put(("k", _msg(3)))
    slot.inbox.put(("k", _msg(2)))
    assert not slot.swap_if_newer() and slot.version == 3 and slot.stale == 3
    assert [v for v, _ in slot.swaps] == [3]


def test_nothing_changes_between_step_boundaries():
    slot = PolicySlot(25, 4, 1 << 20)
    slot.inbox.put(("k", _msg(1)))
    assert slot.swap_if_newer() and slot.version == 1
    first = slot.policy
    slot.inbox.put(("k", _msg(2)))
    assert slot.policy is first and slot.version == 1  # arrival alone swaps nothing
    assert slot.swap_if_newer() and slot.policy is not first and slot.version == 2
    assert slot.policy.act(np.zeros(25, np.float32)).shape == (4,)


def test_malformed_and_mismatched_checkpoints_are_rejected():
    slot = PolicySlot(25, 4, 1 << 20)
    slot.inbox.put(("k", b"\x00" * 64))
    net = PolicyNet(30, 4, (8,))
    slot.inbox.put(("k", CheckpointMessage(5, net.architecture(), net.weights()).to_bytes()))
    assert not slot.swap_if_newer() and slot.version == 0
    assert slot.rejections.total == 2
