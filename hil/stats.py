"""Small statistics shared by success tables and reports."""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["wilson_interval", "gain_interval", "SuccessRow", "merge_rows"]


@dataclass(frozen=True)
class SuccessRow:
    """The evaluator's verdicts over seeded episodes of one policy on one slice."""

    slice: str
    policy: str  # what acted: "nominal skill (nominal sampling)", a policy file, ...
    episodes: int
    successes: int
    ci95: tuple[float, float]  # Wilson 95 % interval of the success rate
    mean_steps: float
    reasons: dict[str, int]  # verdict reason → episodes

    @property
    def rate(self) -> float:
        return self.successes / self.episodes if self.episodes else 0.0


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval for a binomial rate (95 % by default); (0, 1) when n = 0."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def gain_interval(k1: int, n1: int, k0: int, n0: int) -> tuple[float, float]:
    """Newcombe's hybrid Wilson 95 % interval for p1 − p0 (two independent rates)."""
    p1, p0 = k1 / max(1, n1), k0 / max(1, n0)
    l1, u1 = wilson_interval(k1, n1)
    l0, u0 = wilson_interval(k0, n0)
    d = p1 - p0
    return d - math.sqrt((p1 - l1) ** 2 + (u0 - p0) ** 2), d + math.sqrt((u1 - p1) ** 2 + (p0 - l0) ** 2)


def merge_rows(a: SuccessRow, b: SuccessRow) -> SuccessRow:
    """One SuccessRow of two shares of the same policy's episodes."""
    n, k = a.episodes + b.episodes, a.successes + b.successes
    reasons = dict(a.reasons)
    for key, v in b.reasons.items():
        reasons[key] = reasons.get(key, 0) + v
    steps = (a.mean_steps * a.episodes + b.mean_steps * b.episodes) / max(1, n)
    return SuccessRow(a.slice, a.policy, n, k, wilson_interval(k, n), steps, reasons)
