"""The card's pre-registered arms (`[arms]`): which cheaper routes a block runs beside the
online RL candidate, each route's bounded settings, and the engineering owner's
admissible set for controller and skill tuning.

An arm is a candidate made by one named route from the approved starting point (the
routes: `hil.budgets.arms.routes.ROUTES`). Besides each route's settings the plan holds the
data each learning route may use (`sources`), the competence checks' sizes and tolerances,
the supervised evaluation's size, each route's recurring maintenance (engineer-minutes per
quarter, charged in C_maint beside replaced parts) and the rule that picks among several
cheaper arms that meet the KPI (`pick`: lowest cost).

`validate_arms` refuses, before any work, a plan with an unknown arm, a tunable parameter
the cell does not have, missing or inverted bounds, a nominal value outside them, or a
phase the skill does not run the parameter in.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from hil.budgets.arms.routes import RL_DEPENDENT_SOURCES, ROUTE_NAMES, SOURCES
from hil.config import ConfigError, ControllerConfig, SkillConfig
from hil.residual import PHASES

__all__ = ["TunableParam", "TuningPlan", "CalibrationPlan", "DatasetPlan", "OfflinePlan", "PriorDataset", "CorrectionsPlan",
           "Maintenance", "EngineeringRoute", "ArmsPlan", "SKILL_PARAM_PHASES", "PICK_RULES", "nominal_value", "validate_arms", "start_refusals"]

PICK_RULES = ("lowest-cost",)  # among several cheaper arms that meet the KPI, the one the verdict names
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
    # Competence: the search budget is enough when the best score gained at most this much in
    # its last generation (the curve of the best score by generation has flattened).
    flat_tolerance: float = 0.05


@dataclass(frozen=True)
class CalibrationPlan:
    max_force_n: float = 4.0  # a touch ends at this wrist force
    max_speed_m_s: float = 0.01  # probe speed towards a face
    validation_probes: int = 10  # probes on training seeds that validate the routine (its one-time cost)
    max_validation_error_mm: float = 0.25  # competence: the probe's mean residual error on those seeds
    # Every cycle, a two-touch probe of the part's turn in the gripper (hil.budgets.arms.part_probe)
    # before the insertion: its cycle time is charged in ΔT each cycle, its contacts in the record.
    part_probe: bool = False
    max_validation_part_yaw_rad: float = 0.01  # competence: its mean residual turn error on the validation seeds


@dataclass(frozen=True)
class CorrectionsPlan:
    """The cheaper arms' own corrections (source baseline-corrections): the person watches this
    many baseline episodes on seeds of their own (hil.budgets.arms.corrections)."""

    watched_episodes: int = 300  # about the online block's 33-minute shift in watch time, at ~6 s an episode


@dataclass(frozen=True)
class DatasetPlan:
    epochs: int = 60
    include_corrections: bool = True  # the person's corrections of the baseline (baseline-corrections), as residuals
    # Competence: BC on the demos alone, on this many episodes per slice (the failure slice and
    # nominal, on competence seeds), must reach the baseline's success less the card's margin.
    competence_episodes: int = 50


@dataclass(frozen=True)
class OfflinePlan:
    methods: tuple[str, ...] = ("iql", "cql")
    steps: int = 3000  # gradient steps per method
    batch_size: int = 256
    min_transitions: int = 1000  # a smaller dataset is refused as too small for the batch
    # The data it learns from (hil.budgets.arms.sources). The "offline" route may not use what
    # exists only because the online block ran; "offline-replay" does, and is labelled RL-dependent.
    sources: tuple[str, ...] = ("demos", "baseline-corrections")
    # Competence: the critic's loss over the last fifth of the steps differs from the fifth
    # before by at most this fraction (the loss curve has flattened).
    flat_tolerance: float = 0.25


@dataclass(frozen=True)
class PriorDataset:
    """A pre-registered dataset (demo-format MCAP episodes) and what its collection cost."""

    path: str = ""  # "" = none
    human_min: float = 0.0  # skilled human minutes it took to collect
    cell_min: float = 0.0  # cell time it took (charged at the reset weight)


@dataclass(frozen=True)
class EngineeringRoute:
    """A fix a team could build instead of learning one, that no arm can run: a change to the
    skill or the cell itself. The report names it and what it would cost, at the human weight;
    its success is not measured by the block."""

    name: str
    changes: str  # what the team would change
    defect: str = ""  # the defect class it addresses
    engineer_min: float = 0.0  # one-time engineering, engineer-minutes (design, code, validation)
    maintenance_min: float = 0.0  # recurring upkeep, engineer-minutes per quarter


@dataclass(frozen=True)
class Maintenance:
    """Recurring maintenance per route, engineer-minutes per quarter: what keeps its fix working
    (charged in C_maint at the human weight, beside replaced parts)."""

    online: float = 0.0  # the reward classifier, its challenge set, the randomization manifest
    calibration: float = 0.0  # the probe's upkeep and re-runs
    tuning: float = 0.0  # re-validating the gains
    dataset: float = 0.0  # more labelling
    offline: float = 0.0  # re-fitting on new data
    residual_zero: float = 0.0

    def of(self, route: str) -> float:
        return float(getattr(self, route.removesuffix("-replay").replace("-", "_"), 0.0))


@dataclass(frozen=True)
class ArmsPlan:
    run: tuple[str, ...] = ()  # the arms this card pre-registers, besides the RL candidate
    # A cheaper arm within this much success of the RL candidate, at a lower cost, makes it NO_RL.
    non_inferiority_margin: float = 0.05
    pick: str = "lowest-cost"  # which of several cheaper arms that meet the KPI decides (PICK_RULES)
    # The supervised evaluation: this many episodes of each arm on the first evaluation seeds,
    # with the seeded person model watching; its takeovers per episode enter ΔI.
    supervised_episodes: int = 40
    prior: PriorDataset = field(default_factory=PriorDataset)
    maintenance: Maintenance = field(default_factory=Maintenance)
    calibration: CalibrationPlan = field(default_factory=CalibrationPlan)
    engineering: tuple[EngineeringRoute, ...] = ()  # routes the report names and costs, never runs
    corrections: CorrectionsPlan = field(default_factory=CorrectionsPlan)
    tuning: TuningPlan = field(default_factory=TuningPlan)
    dataset: DatasetPlan = field(default_factory=DatasetPlan)
    offline: OfflinePlan = field(default_factory=OfflinePlan)
    offline_replay: OfflinePlan = field(default_factory=lambda: OfflinePlan(sources=("demos", "online-replay")))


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


def start_refusals(plan: ArmsPlan) -> list[str]:
    """What a new block refuses in a plan that an older block's frozen card may still hold (its
    report marks such an arm RL-dependent instead): a cheaper offline arm on RL-dependent data."""
    dependent = [x for x in plan.offline.sources if x in RL_DEPENDENT_SOURCES]
    if not dependent:
        return []
    return [f"arms.offline.sources: {', '.join(dependent)} exist only because the online block ran "
            "(the online block's interventions are corrections of the learning policy); use "
            "baseline-corrections, or run the offline-replay arm for them (labelled RL-dependent, "
            "never a cheaper alternative)"]


def validate_arms(plan: ArmsPlan) -> list[str]:
    """Every reason the plan cannot run (empty: it can)."""
    bad = [f"arms.run: unknown arm {a!r} (known: {', '.join(ROUTE_NAMES)})" for a in plan.run if a not in ROUTE_NAMES]
    if plan.pick not in PICK_RULES:
        bad.append(f"arms.pick = {plan.pick!r} (known: {', '.join(PICK_RULES)})")
    for key, offline in (("offline", plan.offline), ("offline_replay", plan.offline_replay)):
        unknown = [x for x in offline.sources if x not in SOURCES]
        if unknown or not offline.sources:
            bad.append(f"arms.{key}.sources: {list(offline.sources)} (known: {', '.join(SOURCES)})")
    if "prior" in plan.offline.sources + plan.offline_replay.sources and not plan.prior.path:
        bad.append("arms.prior.path: a source 'prior' needs the pre-registered dataset's folder")
    bad += [f"arms.maintenance.{k} = {v} (< 0)" for k, v in vars(plan.maintenance).items() if v < 0]
    bad += [f"arms.engineering {e.name!r}: engineer_min and maintenance_min must be ≥ 0" for e in plan.engineering
            if e.engineer_min < 0 or e.maintenance_min < 0]
    bad += [f"arms.engineering {e.name!r}: the name of a route an arm runs" for e in plan.engineering
            if e.name in ROUTE_NAMES or not e.name]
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
              "calibration.validation_probes": plan.calibration.validation_probes,
              "dataset.competence_episodes": plan.dataset.competence_episodes,
              "corrections.watched_episodes": plan.corrections.watched_episodes}
    if plan.supervised_episodes < 0:
        bad.append(f"arms.supervised_episodes = {plan.supervised_episodes} (< 0; 0 = no supervised evaluation)")
    bad += [f"arms.{k} = {v} (< 1)" for k, v in counts.items() if v < 1]
    if t.population < 4:  # below 4 CMA-ES's rank-μ weights degenerate (a division by zero in `cmaes`)
        bad.append(f"arms.tuning.population = {t.population}: CMA-ES needs at least 4")
    bad += [f"arms.offline.methods: unknown {m!r} (iql, cql)" for m in plan.offline.methods if m not in ("iql", "cql")]
    c = plan.calibration
    if not 0.5 <= c.max_force_n <= 20.0 or not 0.001 <= c.max_speed_m_s <= 0.05:
        bad.append(f"arms.calibration: force cap {c.max_force_n} N (0.5–20) or speed cap {c.max_speed_m_s} m/s "
                   "(0.001–0.05) out of range")
    return bad
