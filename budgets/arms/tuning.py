"""Controller and skill tuning (the parameter-adaptation route beside RL): CMA-ES (the
`cmaes` library) over the engineering owner's admissible set, on simulation rollouts of
the training slice with seeds disjoint from every evaluation's.

Each candidate passes a stability test before it is scored: on the nominal bins (the
manifest's slices named after its clearance bins), no instability fallback fires, the
protective stops do not exceed the approved parameters' on the same seeds, and neither
does the count of contact-force oscillations (consecutive |F| swings above
`max_force_swing_n` with alternating sign). An unstable candidate gets the worst score.
Score = evaluator success rate + `reward_weight` × mean return, on common seeds.

The search works in the unit cube; `Admissible.from_unit` maps back into [low, high]
and clips (and counts) anything outside, so no produced parameter leaves the set.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, replace

import numpy as np
from cmaes import CMA

from hil.budgets.arms.hooks import GainSchedule
from hil.actors.evaluate import run_episodes
from hil.actors.hooks import ActorHook, EpisodeEnd, StepDone
from hil.budgets.arms.plan import TunableParam, TuningPlan, nominal_value
from hil.cell.protocol import adaptable_cell_of
from hil.config import HilConfig
from hil.seeds import seed_range

__all__ = ["Admissible", "Rollouts", "Trial", "TuningResult", "tuned_config", "rollout", "tune",
           "TRAIN_SEED0", "STABILITY_SEED0"]
log = logging.getLogger("hil.tuning")

TRAIN_SEED0 = seed_range("tuning").start  # training-slice rollouts, disjoint from every evaluation (hil.seeds)
STABILITY_SEED0 = seed_range("tuning-stability").start
_UNSTABLE = 10.0  # CMA-ES minimizes −score; any real score is ≥ −1 − reward_weight × |return|


@dataclass(frozen=True)
class Admissible:
    params: tuple[TunableParam, ...]

    def from_unit(self, x: np.ndarray) -> tuple[dict[str, float], list[str]]:
        """Unit-cube point → parameter values inside [low, high]; names that had to be clipped."""
        values, clipped = {}, []
        for p, xi in zip(self.params, np.asarray(x, dtype=np.float64)):
            if not math.isfinite(xi) or not 0.0 <= xi <= 1.0:
                clipped.append(p.name)
                xi = 0.5 if not math.isfinite(xi) else min(max(xi, 0.0), 1.0)
            values[p.name] = float(min(max(p.low + xi * (p.high - p.low), p.low), p.high))
        if clipped:
            log.info("tuning: clipped %s into the admissible set", ", ".join(clipped))
        return values, clipped

    def to_unit(self, values: dict[str, float]) -> np.ndarray:
        return np.array([(values[p.name] - p.low) / (p.high - p.low) for p in self.params])

    def nominal(self) -> dict[str, float]:
        return {p.name: nominal_value(p.name) for p in self.params}


def tuned_config(cfg: HilConfig, values: dict[str, float], swing_n: float) -> HilConfig:
    """The nominal skill with the tuned skill parameters; controller gains go through `GainSchedule`."""
    skill = {k.split(".", 1)[1]: v for k, v in values.items() if k.startswith("skill.")}
    cell = replace(cfg.cell, skill=replace(cfg.cell.skill, **skill), gain_guard_swing_n=swing_n)
    return replace(cfg, cell=cell, actor=replace(cfg.actor, mode="nominal"))


class _Meter(ActorHook):
    """Exposure, oscillations and stops of rollouts, from the cell's step records."""

    RANK = {"after": 70}

    def __init__(self, swing_n: float, period_s: float) -> None:
        self.swing_n, self.period = swing_n, period_s
        self.impulse = 0.0
        self.oscillations = 0
        self.stops = 0
        self.fallbacks = 0
        self._hist = (0.0, 0.0)

    def after(self, step: StepDone) -> StepDone:
        f = float(step.record.force_n)
        f1, f2 = self._hist
        self._hist = (f, f1) if step.t > 1 else (f, 0.0)
        if step.t > 2 and (f - f1) * (f1 - f2) < 0 and min(abs(f - f1), abs(f1 - f2)) > self.swing_n:
            self.oscillations += 1
        self.impulse += f * self.period
        self.fallbacks += bool(getattr(step.record, "gain_fallback", ""))
        return step

    def end(self, end: EpisodeEnd) -> EpisodeEnd:
        self.stops += end.verdict_reason == "protective stop"
        self._hist = (0.0, 0.0)
        return end


@dataclass(frozen=True)
class Rollouts:
    success: float
    mean_return: float
    stops: int
    oscillations: int
    fallbacks: int
    steps: int
    impulse_ns: float


def rollout(cfg: HilConfig, plan: TuningPlan, values: dict[str, float], slice_name: str, episodes: int,
            seed0: int, out_dir=None, name: str = "tuning") -> Rollouts:
    """The nominal skill with `values` on `episodes` seeds from seed0, metered."""
    run_cfg = tuned_config(cfg, values, plan.max_force_swing_n)
    meters: list[_Meter] = []

    def hooks(env, loop):
        meters.append(_Meter(plan.max_force_swing_n, loop.period_s))
        return [GainSchedule(loop.id, adaptable_cell_of(env), loop.events, values, plan.params), meters[-1]]

    records, loop = run_episodes(run_cfg, "", slice_name, episodes, seed0, out_dir, hooks, name=name)
    m = meters[0]
    return Rollouts(loop.stats.successes / max(1, episodes), float(np.mean([r.return_ for r in records])), m.stops,
                    m.oscillations, m.fallbacks, loop.stats.steps, m.impulse)


@dataclass(frozen=True)
class Trial:
    values: dict
    score: float | None  # None: refused by the stability test
    why: str = ""


@dataclass(frozen=True)
class TuningResult:
    best: dict  # parameter → tuned value (the approved values when nothing beat them)
    best_score: float
    nominal_score: float
    trials: tuple[Trial, ...]
    env_steps: int
    impulse_ns: float
    unstable: int  # candidates refused by the stability test
    clipped: int  # asked points clipped into the admissible set
    wall_s: float
    best_by_generation: tuple[float, ...] = ()  # the best score so far after each generation (the approved first)


def tune(cfg: HilConfig, plan: TuningPlan, slice_name: str, nominal_bins: tuple[str, ...], progress=None,
         objective=None) -> TuningResult:
    """CMA-ES over the admissible set. `objective(values) → (score | None, why)` replaces the
    rollouts (tests); by default each candidate is stability-tested, then scored."""
    t0 = time.monotonic()
    space = Admissible(plan.params)
    totals = {"steps": 0, "impulse": 0.0}

    def run(values, slice_name, n, seed0):
        r = rollout(cfg, plan, values, slice_name, n, seed0)
        totals["steps"] += r.steps
        totals["impulse"] += r.impulse_ns
        return r

    reference = {b: run(space.nominal(), b, plan.stability_episodes, STABILITY_SEED0) for b in nominal_bins}

    def default_objective(values):
        for b in nominal_bins:
            ref = reference[b]  # the approved values' own stability runs are the reference: not run again
            r = ref if values == space.nominal() else run(values, b, plan.stability_episodes, STABILITY_SEED0)
            if r.fallbacks or r.stops > ref.stops or r.oscillations > ref.oscillations:
                return None, (f"unstable on {b}: {r.fallbacks} fallbacks, stops {r.stops} (approved {ref.stops}), "
                              f"oscillations {r.oscillations} (approved {ref.oscillations})")
        r = run(values, slice_name, plan.rollout_episodes, TRAIN_SEED0)
        return r.success + plan.reward_weight * r.mean_return, f"success {r.success:.2f}"

    objective = objective or default_objective
    nominal_score, _ = objective(space.nominal())
    nominal_score = nominal_score if nominal_score is not None else -_UNSTABLE
    best, best_score = space.nominal(), nominal_score
    opt = CMA(mean=np.clip(space.to_unit(space.nominal()), 0.0, 1.0), sigma=0.25,
              bounds=np.array([[0.0, 1.0]] * len(plan.params)), seed=plan.seed, population_size=plan.population)
    trials, clipped, unstable = [], 0, 0
    curve = [best_score]
    for gen in range(plan.generations):
        told = []
        for _ in range(plan.population):
            x = opt.ask()
            values, out = space.from_unit(x)
            clipped += bool(out)
            score, why = objective(values)
            unstable += score is None
            trials.append(Trial(values, score, why))
            told.append((x, _UNSTABLE if score is None else -score))
            if score is not None and score > best_score:
                best, best_score = values, score
        opt.tell(told)
        curve.append(best_score)
        if progress:
            progress(gen + 1, plan.generations, best_score)
    return TuningResult(best, best_score, nominal_score, tuple(trials), totals["steps"], totals["impulse"], unstable,
                        clipped, time.monotonic() - t0, tuple(curve))
