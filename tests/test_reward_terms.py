import numpy as np
import pytest

from hil.cell.reward_terms import RewardInput, compute_reward_terms
from hil.config import RewardWeights

W = RewardWeights()
MOUTH = (0.55, 0.0, 0.025)
Z4 = np.zeros(4)


def _in(tcp, force=0.0, actions=(Z4, Z4, Z4), outside=False):
    return RewardInput(tcp=tcp, hole_mouth=MOUTH, footprint_half=0.012, success_depth=0.018, force_n=force,
                       force_free_n=5.0, actions=actions, outside=outside)


def test_progress_terms_have_the_right_sign():
    t = compute_reward_terms(_in((0.56, 0.0, 0.05)), _in((0.55, 0.0, 0.04)), W)
    assert t.pose_progress > 0 and t.depth_progress == 0
    t = compute_reward_terms(_in((0.55, 0.0, 0.02)), _in((0.55, 0.0, 0.01)), W)
    assert t.depth_progress == pytest.approx(0.01) and t.success == 0.0
    t = compute_reward_terms(_in((0.55, 0.0, 0.01)), _in((0.55, 0.0, 0.005)), W)
    assert t.success == 1.0


def test_depth_beside_the_hole_earns_nothing():
    t = compute_reward_terms(_in((0.60, 0.0, 0.02)), _in((0.60, 0.0, 0.0)), W)
    assert t.depth_progress == 0.0 and t.success == 0.0


def test_penalties_and_total():
    a0, a1, a2 = np.ones(4), np.zeros(4), np.ones(4)
    t = compute_reward_terms(_in((0.55, 0, 0.05)), _in((0.55, 0, 0.05), force=15.0, actions=(a0, a1, a2), outside=True), W)
    assert t.force_penalty == pytest.approx(2.0)
    assert t.jerk_penalty == pytest.approx(16.0)
    assert t.outside == 1.0
    expected = -W.force * 2.0 - W.jerk * 16.0 - W.outside
    assert t.total == pytest.approx(expected)
    assert compute_reward_terms(_in((0.55, 0, 0.05)), _in((0.55, 0, 0.05), force=4.0), W).force_penalty == 0.0


def test_protective_stop_is_charged_once_on_the_step_it_latches():
    w = RewardWeights(protective_stop=5.0)
    here = (0.55, 0.0, 0.03)
    stopped = RewardInput(tcp=here, hole_mouth=MOUTH, footprint_half=0.012, success_depth=0.018, force_n=0.0,
                          force_free_n=5.0, actions=(Z4, Z4, Z4), outside=False, protective_stop=True)
    t = compute_reward_terms(_in(here), stopped, w)
    assert t.protective_stop == 1.0 and t.total == pytest.approx(-5.0)
    assert compute_reward_terms(stopped, stopped, w).protective_stop == 0.0  # latched: not charged again
    assert compute_reward_terms(_in(here), stopped, W).total == 0.0  # weight 0: the term is logged, not paid
