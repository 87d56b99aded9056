"""Reward terms of the insertion cell, each computed and logged separately.

r = w_p·Δp + w_d·Δd + w_c·1[success] − w_f·φ(F) − w_j·ψ(jerk) − w_o·1[outside] − w_s·1[stop]

This is a shaped proxy, not the objective: its success indicator only checks depth
inside the hole footprint, deliberately independent of `hil.evaluator` (which this
module must not import), so that proxy and evaluator can disagree and be compared.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hil.config import RewardWeights

__all__ = ["RewardTerms", "RewardInput", "compute_reward_terms"]


@dataclass(frozen=True)
class RewardTerms:
    pose_progress: float  # m closer to the hole mouth this step
    depth_progress: float  # m deeper inside the hole footprint this step
    success: float  # 1.0 when the proxy says inserted
    force_penalty: float  # φ(F) = max(0, |F| − F_free) / F_free
    jerk_penalty: float  # ψ = ‖a_t − 2a_{t−1} + a_{t−2}‖² (normalized action units)
    outside: float  # 1.0 when the TCP is outside the workspace box
    protective_stop: float  # 1.0 on the step a protective stop ended the episode
    total: float


@dataclass(frozen=True)
class RewardInput:
    """What the reward may see at one step (true state; the classifier comes later)."""

    tcp: tuple[float, float, float]  # m
    hole_mouth: tuple[float, float, float]  # m, hole centre at the fixture top
    footprint_half: float  # m, half-width of hole plus chamfer
    success_depth: float  # m
    force_n: float
    force_free_n: float
    actions: tuple[np.ndarray, np.ndarray, np.ndarray]  # a_t, a_{t-1}, a_{t-2}, each (4,)
    outside: bool
    protective_stop: bool = False  # latched by Π_C or the arm reflex: the episode ends here


def _depth_in_footprint(tcp: tuple[float, ...], mouth: tuple[float, ...], half: float) -> float:
    if abs(tcp[0] - mouth[0]) > half or abs(tcp[1] - mouth[1]) > half:
        return 0.0
    return max(0.0, mouth[2] - tcp[2])


def compute_reward_terms(prev: RewardInput, now: RewardInput, w: RewardWeights) -> RewardTerms:
    """Terms for the transition prev → now, and their weighted total."""
    d_prev = math.dist(prev.tcp, prev.hole_mouth)
    d_now = math.dist(now.tcp, now.hole_mouth)
    depth_now = _depth_in_footprint(now.tcp, now.hole_mouth, now.footprint_half)
    depth_prev = _depth_in_footprint(prev.tcp, prev.hole_mouth, prev.footprint_half)
    a0, a1, a2 = now.actions
    j = a0 - 2 * a1 + a2
    jerk = float(j @ j)
    force = max(0.0, now.force_n - now.force_free_n) / now.force_free_n
    success = 1.0 if depth_now >= now.success_depth else 0.0
    outside = 1.0 if now.outside else 0.0
    stop = 1.0 if now.protective_stop and not prev.protective_stop else 0.0
    pose = d_prev - d_now
    depth = depth_now - depth_prev
    total = (
        w.pose_progress * pose
        + w.depth_progress * depth
        + w.success * success
        - w.force * force
        - w.jerk * jerk
        - w.outside * outside
        - w.protective_stop * stop
    )
    return RewardTerms(pose, depth, success, force, jerk, outside, stop, total)
