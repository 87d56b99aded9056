"""The card's pre-registered arms (`[arms]`): which cheaper routes a block runs beside the
online RL candidate, each route's bounded settings, and the engineering owner's
admissible set for controller and skill tuning.

An arm is a candidate made by one named route from the approved starting point:

    residual-zero  the residual with δa = 0: must reproduce the baseline bit for bit
    calibration    a bounded touch probe re-identifies the fixture pose (system identification)
    tuning         CMA-ES over the admissible controller and skill parameters (parameter adaptation)
    dataset        BC residual on the demos plus the block's corrections (HG-DAgger style)
    offline        IQL / CQL on the block's fixed replay, no new interaction (offline refinement)

`validate_arms` refuses, before any work, a plan with an unknown arm, a tunable parameter
the cell does not have, missing or inverted bounds, a nominal value outside them, or a
phase the skill does not run the parameter in.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from hil.config import ConfigError, ControllerConfig, SkillConfig
from hil.residual import PHASES

__all__ = ["ARM_ROUTES", "DEFECT_CLASS", "TunableParam", "TuningPlan", "CalibrationPlan", "DatasetPlan",
           "OfflinePlan", "ArmsPlan", "SKILL_PARAM_PHASES", "nominal_value", "validate_arms"]

ARM_ROUTES = ("residual-zero", "calibration", "tuning", "dataset", "offline")
# The defect class a winning cheaper arm points to (the report and the NO_RL reason name it).
DEFECT_CLASS = {"calibration": "calibration", "tuning": "controller", "dataset": "data", "offline": "data",
                "residual-zero": "none (the baseline itself)"}
# Where the skill reads each tunable skill parameter: it can only change there.
SKILL_PARAM_PHASES = {"search_pitch_m": ("insert",), "search_step_m": ("insert",), "search_force_n": ("insert",),
                      "push_force_n": ("insert",), "insert_speed_m": ("insert",), "hover_m": ("approach", "align"),
                      "contact_m": ("descend",), "gain": PHASES}
CONTROLLER_PARAMS = ("stiffness_pos", "damping_pos", "stiffness_rot", "damping_rot", "max_target_lag_m")


@dataclass(frozen=True)
class TunableParam:
    """One admissible parameter: `name` is "controller.<field>" or "skill.<field>"; the tuned value
    stays in [low, high]; a controller gain changes by at most `max_rate` per control step when
    the schedule switches it (0 = at once) and only in `phases` (the nominal value elsewhere)."""

    name: str = ""
    low: float | None = None
    high: float | None = None
    max_rate: float = 0.0
    phases: tuple[str, ...] = PHASES


@dataclass(frozen=True)
class TuningPlan:
    params: tuple[TunableParam, ...] = ()
    population: int = 6  # CMA-ES population per generation
    generations: int = 5
    rollout_episodes: int = 16  # per candidate on the training slice (seeds disjoint from evaluation)
    stability_episodes: int = 6  # per nominal bin, before a candidate is scored
    max_force_swing_n: float = 25.0  # contact-force oscillation bound: |ΔF| with alternating sign, N per step
    reward_weight: float = 0.01  # score = success rate + reward_weight × mean return
    seed: int = 0


@dataclass(frozen=True)
class CalibrationPlan:
    max_force_n: float = 4.0  # a touch ends at this wrist force
    max_speed_m_s: float = 0.01  # probe speed towards a face
    validation_probes: int = 10  # probes on training seeds that validate the routine (its one-time cost)


@dataclass(frozen=True)
class DatasetPlan:
    epochs: int = 60
    include_corrections: bool = True  # the block's operator steps, relabelled as residuals


@dataclass(frozen=True)
class OfflinePlan:
    methods: tuple[str, ...] = ("iql", "cql")
    steps: int = 3000  # gradient steps per method
    batch_size: int = 256
    min_transitions: int = 1000  # a smaller replay is refused as too small for the batch


@dataclass(frozen=True)
class ArmsPlan:
    run: tuple[str, ...] = ()  # the arms this card pre-registers, besides the RL candidate
    # A cheaper arm within this much success of the RL candidate, at a lower cost, makes it NO_RL.
    non_inferiority_margin: float = 0.05
    calibration: CalibrationPlan = field(default_factory=CalibrationPlan)
    tuning: TuningPlan = field(default_factory=TuningPlan)
    dataset: DatasetPlan = field(default_factory=DatasetPlan)
    offline: OfflinePlan = field(default_factory=OfflinePlan)


def nominal_value(name: str) -> float:
    """The approved value of a tunable parameter (the config's default)."""
    group, _, attr = name.partition(".")
    source = {"controller": ControllerConfig(), "skill": SkillConfig()}.get(group)
    if source is None or not hasattr(source, attr):
        raise ConfigError(f"unknown tunable parameter {name!r}")
    return float(getattr(source, attr))


def _check_param(p: TunableParam) -> str:
    group, _, attr = p.name.partition(".")
    known = (group == "controller" and attr in CONTROLLER_PARAMS) or (group == "skill" and attr in SKILL_PARAM_PHASES)
    if not known:
        return (f"unknown tunable parameter {p.name!r} (controller.{{{','.join(CONTROLLER_PARAMS)}}} or "
                f"skill.{{{','.join(SKILL_PARAM_PHASES)}}})")
    if p.low is None or p.high is None:
        return f"{p.name}: low and high bounds are both required"
    if not p.low < p.high:
        return f"{p.name}: bounds inverted or empty ({p.low} ≥ {p.high})"
    nominal = nominal_value(p.name)
    if not p.low <= nominal <= p.high:
        return f"{p.name}: the nominal value {nominal} lies outside [{p.low}, {p.high}]"
    if p.max_rate < 0:
        return f"{p.name}: max_rate {p.max_rate} < 0"
    bad = [ph for ph in p.phases if ph not in PHASES]
    if bad or not p.phases:
        return f"{p.name}: phases {list(p.phases)} must be a non-empty subset of {list(PHASES)}"
    if group == "skill" and not set(SKILL_PARAM_PHASES[attr]) <= set(p.phases):
        return (f"{p.name}: the skill reads it in {list(SKILL_PARAM_PHASES[attr])}, "
                f"so the card must allow those phases (it allows {list(p.phases)})")
    return ""


def validate_arms(plan: ArmsPlan) -> list[str]:
    """Every reason the plan cannot run (empty: it can)."""
    bad = [f"arms.run: unknown arm {a!r} (known: {', '.join(ARM_ROUTES)})" for a in plan.run if a not in ARM_ROUTES]
    if len(set(plan.run)) != len(plan.run):
        bad.append("arms.run lists an arm twice")
    if not 0.0 <= plan.non_inferiority_margin <= 1.0:
        bad.append(f"arms.non_inferiority_margin = {plan.non_inferiority_margin}")
    t = plan.tuning
    if "tuning" in plan.run and not t.params:
        bad.append("arms.tuning.params: the tuning arm needs the admissible set")
    names = [p.name for p in t.params]
    if len(set(names)) != len(names):
        bad.append("arms.tuning.params lists a parameter twice")
    bad += [f"arms.tuning.params: {why}" for why in map(_check_param, t.params) if why]
    counts = {"tuning.population": t.population, "tuning.generations": t.generations, "tuning.rollout_episodes": t.rollout_episodes,
              "tuning.stability_episodes": t.stability_episodes, "dataset.epochs": plan.dataset.epochs,
              "offline.steps": plan.offline.steps, "offline.batch_size": plan.offline.batch_size,
              "calibration.validation_probes": plan.calibration.validation_probes}
    bad += [f"arms.{k} = {v} (< 1)" for k, v in counts.items() if v < 1]
    if t.population < 4:  # below 4 CMA-ES's rank-μ weights degenerate (a division by zero in `cmaes`)
        bad.append(f"arms.tuning.population = {t.population}: CMA-ES needs at least 4")
    bad += [f"arms.offline.methods: unknown {m!r} (iql, cql)" for m in plan.offline.methods if m not in ("iql", "cql")]
    c = plan.calibration
    if not 0.5 <= c.max_force_n <= 20.0 or not 0.001 <= c.max_speed_m_s <= 0.05:
        bad.append(f"arms.calibration: force cap {c.max_force_n} N (0.5–20) or speed cap {c.max_speed_m_s} m/s "
                   "(0.001–0.05) out of range")
    return bad
