"""Π_C never sends an action outside its limits and records every change it makes."""

from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.cell.model import PANDA_Q_HOME, PANDA_Q_MAX, PANDA_Q_MIN, PANDA_QD_MAX
from hil.config import SafetyConfig
from hil.safety import SafetyLayer

CFG = SafetyConfig()
SCALE = 0.01


@dataclass
class Arm:
    tcp_pos: np.ndarray
    q: np.ndarray
    jacobian: np.ndarray
    wrist_force_n: float = 0.0
    scale_pos_m: float = SCALE
    scale_yaw_rad: float = 0.05
    period_s: float = 0.1


def _jacobian(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.normal(size=(6, 7)) * 0.3


floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
actions = st.lists(floats, min_size=4, max_size=4)
inside = st.tuples(*(st.floats(lo, hi) for lo, hi in zip(CFG.workspace_lo, CFG.workspace_hi)))


@settings(max_examples=400, deadline=None)
@given(seq=st.lists(actions, min_size=1, max_size=6), tcp=inside, jseed=st.integers(0, 50),
       qfrac=st.lists(st.floats(0.0, 1.0), min_size=7, max_size=7))
def test_projection_respects_every_limit(seq, tcp, jseed, qfrac):
    layer = SafetyLayer(CFG)
    q = PANDA_Q_MIN + np.array(qfrac) * (PANDA_Q_MAX - PANDA_Q_MIN)
    arm = Arm(np.array(tcp), q, _jacobian(jseed))
    prev = np.zeros(4)
    for raw in seq:
        p = layer.project(raw, arm)
        sent = p.sent
        assert sent.shape == (4,) and np.all(np.isfinite(sent))
        assert np.all(np.abs(sent) <= 1.0)
        target = arm.tcp_pos + sent[:3] * SCALE
        assert np.all(target >= np.array(CFG.workspace_lo) - 1e-9)
        assert np.all(target <= np.array(CFG.workspace_hi) + 1e-9)
        if not (p.flags.rate_yielded or p.flags.rejected):  # a rejection holds (zero) at once
            assert np.all(np.abs(sent - prev) <= CFG.max_rate + 1e-9)
        # First-order joint motion never enters the margin from outside it.
        dq = np.linalg.pinv(arm.jacobian) @ np.array([*(sent[:3] * SCALE), 0, 0, sent[3] * 0.05])
        lo, hi = PANDA_Q_MIN + CFG.joint_margin_rad, PANDA_Q_MAX - CFG.joint_margin_rad
        assert np.all((q + dq <= hi + 1e-9) | (dq <= 1e-12))
        assert np.all((q + dq >= lo - 1e-9) | (dq >= -1e-12))
        assert np.all(np.abs(dq) / arm.period_s <= PANDA_QD_MAX + 1e-9)
        # Every change is on the record.
        proposal = np.array(raw, dtype=float)
        if np.all(np.isfinite(proposal)):
            assert np.allclose(p.delta, sent - proposal)
            if not np.array_equal(sent, proposal):
                assert p.changed and p.flags.names()
        else:
            assert p.flags.rejected_nonfinite and np.all(sent == 0)
        prev = sent


def test_an_action_inside_every_limit_passes_unchanged():
    layer = SafetyLayer(CFG)
    arm = Arm(np.array([0.5, 0.0, 0.1]), PANDA_Q_HOME.copy(), _jacobian(0))
    p = layer.project([0.2, -0.1, 0.3, 0.05], arm)
    assert not p.changed and np.array_equal(p.sent, [0.2, -0.1, 0.3, 0.05]) and not np.any(p.delta)


def test_counts_and_flags_name_what_happened():
    layer = SafetyLayer(CFG)
    arm = Arm(np.array([0.5, 0.0, 0.1]), PANDA_Q_HOME.copy(), _jacobian(0))
    p = layer.project([5.0, 0.0, 0.0, 0.0], arm)
    assert p.flags.box and p.flags.rate and p.sent[0] == pytest.approx(CFG.max_rate)
    assert layer.counts["box"] == 1


def test_workspace_edge_blocks_outward_motion():
    layer = SafetyLayer(CFG)
    arm = Arm(np.array([0.5, 0.0, CFG.workspace_lo[2] + 0.002]), PANDA_Q_HOME.copy(), _jacobian(1))
    p = layer.project([0.0, 0.0, -0.5, 0.0], arm)
    assert p.flags.workspace
    assert p.sent[2] == pytest.approx(-0.2)


def test_wrong_shape_and_garbage_are_rejected():
    layer = SafetyLayer(CFG)
    arm = Arm(np.array([0.5, 0.0, 0.1]), PANDA_Q_HOME.copy(), _jacobian(0))
    for bad in ([0.1, 0.2], [[0.1] * 4] * 2, "abcd", None):
        p = layer.project(bad, arm)
        assert p.flags.rejected_shape and np.all(p.sent == 0)


def test_stale_action_is_rejected_with_injected_clock():
    now = [100.0]
    layer = SafetyLayer(CFG, clock=lambda: now[0])
    arm = Arm(np.array([0.5, 0.0, 0.1]), PANDA_Q_HOME.copy(), _jacobian(0))
    fresh = layer.project([0.1, 0, 0, 0], arm, stamp=now[0] - 0.01)
    assert not fresh.flags.rejected and fresh.sent[0] == pytest.approx(0.1)
    stale = layer.project([0.1, 0, 0, 0], arm, stamp=now[0] - CFG.deadline_s - 0.001)
    assert stale.flags.rejected_stale and np.all(stale.sent == 0)
    assert stale.age_s == pytest.approx(CFG.deadline_s + 0.001)


def test_force_limit_raises_a_latched_protective_stop():
    layer = SafetyLayer(CFG)
    arm = Arm(np.array([0.5, 0.0, 0.1]), PANDA_Q_HOME.copy(), _jacobian(0), wrist_force_n=CFG.force_limit_n + 1)
    assert layer.project([0.1, 0, 0, 0], arm).flags.protective_stop
    arm.wrist_force_n = 0.0
    p = layer.project([0.1, 0, 0, 0], arm)
    assert p.flags.protective_stop and np.all(p.sent == 0)  # latched
    layer.reset()
    assert layer.project([0.1, 0, 0, 0], arm).flags.protective_stop  # a new episode does not clear it
    layer.clear_stop()
    assert not layer.project([0.1, 0, 0, 0], arm).flags.protective_stop


def test_joint_margin_scales_motion_towards_a_limit():
    layer = SafetyLayer(CFG)
    q = PANDA_Q_HOME.copy()
    q[0] = PANDA_Q_MAX[0] - CFG.joint_margin_rad - 1e-4
    jac = np.zeros((6, 7))
    jac[0, 0] = 1.0  # x motion drives joint 1 only
    jac[1:, 1:] = np.eye(5, 6)
    arm = Arm(np.array([0.5, 0.0, 0.1]), q, jac)
    p = layer.project([0.5, 0.0, 0.0, 0.0], arm)
    assert p.flags.joint_margin and 0 <= p.sent[0] < 0.5


def test_joint_speed_limit_scales_fast_motion():
    layer = SafetyLayer(CFG)
    jac = np.zeros((6, 7))
    jac[0, 0] = 0.001  # near-singular: 1 cm of x needs 10 rad of joint 1
    jac[1:, 1:] = np.eye(5, 6)
    arm = Arm(np.array([0.5, 0.0, 0.1]), PANDA_Q_HOME.copy(), jac)
    p = layer.project([0.3, 0.0, 0.0, 0.0], arm)
    assert p.flags.joint_speed
    joint1_speed = p.sent[0] * SCALE / jac[0, 0] / arm.period_s  # rad/s
    assert 0 < joint1_speed <= PANDA_QD_MAX[0] + 1e-9
