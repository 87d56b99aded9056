"""The experiment card: hypothesis, failure slice and the bins under test, matched
baseline, reward version, owners (task, safety, learning, reset, stop), pre-registered
thresholds and gates, ΔV weights with their meaning and signers, the budget (with a
budget per human role), and the bounded-trial envelope a PROMOTE would propose.

`load_card` refuses, with one line, a card that could not support a decision: unsigned
weights, a missing owner, an unknown slice or bin, thresholds out of range, an arm plan that
cannot run (`hil.budgets.arms.plan`).

Written in TOML before a block (`budgets/cards/*.toml`), frozen and hashed when the
block starts (DIR/card.toml, DIR/card.sha256); a block refuses a card whose file
changed mid-block. Editing a card means a new `version`.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

from hil import ENV_ID
from hil.budgets.arms.plan import ArmsPlan, validate_arms
from hil.budgets.owners import OWNER_ROLES, OwnerSignature, check_signature, owner_key, sign_digest
from hil.config import ConfigError, from_dict, read_toml, to_dict

__all__ = ["CardChange", "signature_problems", "sign_card_file", "CARD_PURPOSE", "Thresholds", "DeltaVWeights", "Budget", "HumanBudget", "Owners", "TrialEnvelope", "METER_UNITS",
           "HUMAN_ROLE_OF", "minutes_by_budget_role", "ExperimentCard", "load_card", "validate_card", "card_hash", "DEFAULT_CARD"]

DEFAULT_CARD = Path(__file__).parent / "cards" / "default.toml"


@dataclass(frozen=True)
class Thresholds:
    kpi_success: float = 0.9  # the task KPI: a baseline at or above it needs no RL (NO_RL)
    min_success_gain: float = 0.10  # candidate − baseline, evaluator success on the failure slice
    gain_lower_bound: float = 0.0  # the 95 % lower bound of the gain must exceed this
    max_force_event_increase: float = 0.10  # non-inferiority: peak-force events per episode
    max_protective_stop_increase: float = 0.05  # non-inferiority: protective stops per episode
    # Deadlines from the real clock (`hil.budgets.deadlines`): an action older than this (s,
    # observation → send) is a miss; allowed: this many, or this fraction of the steps if more,
    # in each of training and evaluation.
    action_deadline_s: float = 0.05
    max_deadline_misses: int = 0
    max_deadline_miss_rate: float = 0.001
    peak_force_n: float = 40.0  # a step above this wrist force is a peak-force event
    # Coverage: below this fraction of the planned env steps, or fewer evaluated episodes per
    # arm than eval_episodes, the comparison is not supported (NO_RL).
    min_training_coverage: float = 0.5
    regression_margin: float = 0.05  # Stage B: candidate ≥ baseline − margin on every other slice
    stress_margin: float = 0.05  # Stage B: and under the failure slice's held-out stress sampling
    # Stage B: baseline and candidate on the same seeds per slice and per held-out stress
    # factor, in batches of `regression_batch` until the paired difference's 95 % interval
    # settles non-inferiority either way, at most `regression_episodes` per arm and slice.
    regression_episodes: int = 60
    regression_batch: int = 20
    # Stage A: the reward's success signal against the evaluator, per step overall and in
    # any phase with at least 50 steps; and the share of (success, failure) episode pairs
    # whose returns the reward orders the wrong way (a gamed term shows here).
    max_reward_disagreement: float = 0.05
    max_phase_disagreement: float = 0.20
    max_return_misranking: float = 0.25
    support_max_outside: float = 0.25  # support audit: largest fraction of candidate states outside replay
    support_radius_mm: float = 2.0  # a state is inside support within this lateral/depth distance (mm) ...
    support_radius_rad: float = 0.05  # ... this yaw distance ...
    support_radius_n: float = 5.0  # ... and this force distance of a replay state of the same phase
    shadow_episodes: int = 20  # Stage C: shadow episodes (baseline acts, candidate proposes)
    # Stage C: the candidate's rate of limit hits (workspace, joint margin or speed, force stop,
    # rejection) in shadow may exceed the baseline's own rate by at most this much.
    shadow_max_limit_increase: float = 0.10


@dataclass(frozen=True)
class DeltaVWeights:
    """ΔV = w_s ΔS − w_i ΔI − w_t ΔT − w_h C_human − w_r C_reset − w_x C_exposure − w_m C_maint.

    ΔS, ΔI, ΔT are baseline → candidate changes at evaluation (unassisted): ΔS in success
    rate (0–1), ΔI in interventions + peak-force events + protective stops per episode,
    ΔT in s per episode. The costs are what the block spent. `unit` and `horizon` say what
    one unit of ΔV is worth, so a reader can check the arithmetic."""

    unit: str = "value points"  # what ΔV is counted in
    horizon: str = ""  # the deployment horizon the success weight prices
    success: float = 100.0  # per unit of success rate (1.0 = every episode) over the horizon
    interventions: float = 20.0  # per intervention or unsafe event per episode
    cycle_time: float = 1.0  # per second of mean episode time
    human: float = 1.0  # per minute of skilled human time (supervision, correction, labelling)
    reset: float = 0.5  # per minute of reset labour (cell time)
    exposure: float = 0.01  # per N·s of force impulse
    maintenance: float = 1.0  # per maintenance unit (replaced parts)
    compute: float = 0.0  # per minute of compute wall-clock (training, search, evaluation of an arm)
    min_delta_v: float = 0.0  # PROMOTE needs ΔV above this
    signed_by: tuple[str, ...] = ()  # task, safety and learning owners


@dataclass(frozen=True)
class Budget:
    """Limits per meter (cell time for minutes)."""

    env_steps: int = 20_000
    episodes: int = 1_000
    takeovers: int = 500
    human_minutes: float = 600.0  # all roles
    reset_minutes: float = 600.0
    contact_cycles: int = 2_000
    force_impulse_ns: float = 50_000.0
    peak_force_events: int = 5_000
    protective_stops: int = 100
    human_by_role: "HumanBudget" = field(default_factory=lambda: HumanBudget())


@dataclass(frozen=True)
class HumanBudget:
    """Minutes per human role (cell time); the keeper halts when one is spent."""

    supervision: float = 600.0  # watching the cell through the shift
    correction: float = 600.0  # takeovers, E-stop clears
    reset: float = 600.0  # manual resets, inspections, recoveries
    labeling: float = 600.0  # adjudications of ambiguous rewards


# The role of each human charge (`HumanCharge.role`, the step charge's "supervision") → its budget.
HUMAN_ROLE_OF = {"supervision": "supervision", "supervisor": "correction", "intervention_actor": "correction",
                 "dataset_source": "correction", "safety_operator": "correction", "reset": "reset",
                 "labeling": "labeling", "reward_labeler": "labeling"}


def minutes_by_budget_role(seconds_by_role: dict[str, float]) -> dict[str, float]:
    """Human seconds by charged role → minutes per budgeted role (supervision, correction, reset, labeling)."""
    out = {r: 0.0 for r in ("supervision", "correction", "reset", "labeling")}
    for role, seconds in seconds_by_role.items():
        out[HUMAN_ROLE_OF.get(role, "correction")] += seconds / 60.0
    return out


@dataclass(frozen=True)
class Owners:
    """Who owns what (the card's owners, the promotion checklist's sign-offs): every one is required."""

    task: str = ""
    safety: str = ""
    learning: str = ""
    reset: str = ""  # the reset FSM's owner on a bounded trial
    stop: str = ""  # who may stop a bounded trial


@dataclass(frozen=True)
class TrialEnvelope:
    """Stage D: the bounded-trial card a PROMOTE proposes (no command ever runs it)."""

    max_episodes: int = 50
    max_interactions: int = 5_000  # control steps
    max_speed_m_s: float = 0.05
    max_force_n: float = 40.0
    abort_protective_stops: int = 3
    abort_peak_force_events: int = 10
    rollback_checkpoint: str = ""  # "" = the approved baseline
    # Incident logging on the trial: who logs, where, and what counts as an incident.
    incident_logger: str = ""
    incident_log: str = ""
    incidents: tuple[str, ...] = ("protective stop", "peak-force event", "E-stop", "manual reset",
                                  "any contact outside the envelope", "a deadline miss")
    reviewer: str = "safety"  # the owner role whose `hil trial review` signature the trial card needs


# Every meter of a Budget with its unit, in report order (the keeper meters exactly these).
METER_UNITS = {"env_steps": "steps", "episodes": "episodes", "takeovers": "takeovers", "human_minutes": "min",
               "reset_minutes": "min (cell time)", "contact_cycles": "cycles", "force_impulse_ns": "N·s",
               "peak_force_events": "events", "protective_stops": "stops"}


@dataclass(frozen=True)
class CardChange:
    """One earlier edit of the card, as its owners recorded it: what changed, and whether it was
    made after a block's results under the earlier version had been seen."""

    version: int = 0  # the version the change produced
    change: str = ""
    after_results: bool = False


CARD_PURPOSE = "experiment-card"  # what a card signature signs (bound into the signed message)


@dataclass(frozen=True)
class ExperimentCard:
    id: str = "card"
    version: int = 1
    hypothesis: str = ""
    failure_slice: str = "tight-offset"  # a slice of the cell's manifest, or a label for a stock env
    # The env under test: the insertion cell, or a stock Gymnasium env id with the success rule
    # its episodes are judged by (env_success: an info key such as "is_success" or "succeed", or
    # "return": the episode's return ≥ success_return).
    env_id: str = ENV_ID
    env_success: str = "is_success"
    success_return: float = 0.0
    baseline: str = ""  # approved baseline policy file; "" = the nominal skill (the zero action in a stock env)
    # The approved file's sha256 (required for an action-chunking checkpoint): a file whose hash
    # differs is refused before anything runs (hil.budgets.approval).
    baseline_sha256: str = ""
    reward_version: str = ""  # expected reward version ("" = whatever the block's config gives)
    eval_episodes: int = 30  # per arm
    bins: tuple[str, ...] = ()  # clearance bins under test ("" = the failure slice's)
    owners: Owners = field(default_factory=Owners)
    trial: TrialEnvelope = field(default_factory=TrialEnvelope)
    thresholds: Thresholds = field(default_factory=Thresholds)
    delta_v: DeltaVWeights = field(default_factory=DeltaVWeights)
    budget: Budget = field(default_factory=Budget)
    arms: ArmsPlan = field(default_factory=ArmsPlan)  # the cheaper routes run beside the RL candidate
    history: tuple[CardChange, ...] = ()  # earlier edits: shown in every report
    # Every owner's signature over `card_hash` (which leaves this list out). Written by
    # `hil card sign`, always last in the file; a block starts only when all are valid.
    signatures: tuple[OwnerSignature, ...] = ()


def load_card(path: str | Path, manifest=None) -> ExperimentCard:
    """Read and validate a card (see `validate_card`); ConfigError with one line otherwise."""
    card = from_dict(ExperimentCard, read_toml(path, "experiment card"), "card")
    validate_card(card, manifest, str(path))
    return card


def validate_card(card: ExperimentCard, manifest=None, where: str = "card") -> None:
    """Refuse a card that cannot support a decision. `manifest`: the cell's (default: the built-in one)."""
    from hil.cell.randomization import load_manifest

    def refuse(why: str) -> None:
        raise ConfigError(f"{where}: {why}")

    w, th = card.delta_v, card.thresholds
    missing = [k for k, v in to_dict(card.owners).items() if not str(v).strip()]
    if missing:
        refuse(f"missing owner(s): {', '.join('owners.' + m for m in missing)}")
    if card.trial.reviewer not in OWNER_ROLES:
        refuse(f"trial.reviewer must be an owner role ({', '.join(OWNER_ROLES)}), got {card.trial.reviewer!r}")
    if not (card.trial.incident_logger.strip() and card.trial.incident_log.strip() and card.trial.incidents):
        refuse("the trial envelope needs incident logging: trial.incident_logger, trial.incident_log, trial.incidents")
    manifest = manifest or load_manifest(None)
    from hil.cell.privileged import PRIVILEGED

    if card.baseline.strip().lower() == PRIVILEGED or PRIVILEGED in (r.lower() for r in card.arms.run):
        refuse(f"the {PRIVILEGED} strategy reads the simulator's truth about each part: it only proves a slice "
               "solvable (hil cell check --privileged) and can be neither a baseline nor an arm")
    sha = card.baseline_sha256.strip().lower()
    if sha and (len(sha) != 64 or any(ch not in "0123456789abcdef" for ch in sha)):
        refuse(f"baseline_sha256 must be 64 hex digits, got {card.baseline_sha256!r}")
    if sha and not card.baseline:
        refuse("baseline_sha256 is set but no baseline file is named")
    if card.env_id != ENV_ID:
        if not card.env_success.strip() or any(ch.isspace() for ch in card.env_success):
            refuse(f"env_success must name the info key the env reports success in (is_success, succeed, …) "
                   f"or be 'return', got {card.env_success!r}")
        if card.bins or card.arms.run:
            refuse(f"env {card.env_id!r}: clearance bins and the cheaper arms are the insertion cell's; "
                   "a stock env's card leaves bins and arms.run empty")
    elif card.failure_slice not in manifest.slices:
        refuse(f"unknown failure_slice {card.failure_slice!r} (the manifest has {', '.join(manifest.slices)})")
    unknown = [b for b in card.bins if b not in manifest.clearance_bins]
    if unknown:
        refuse(f"unknown bin(s) {unknown} (the manifest has {', '.join(manifest.clearance_bins)})")
    rates = {"kpi_success": th.kpi_success, "min_success_gain": th.min_success_gain,
             "min_training_coverage": th.min_training_coverage, "support_max_outside": th.support_max_outside,
             "shadow_max_limit_increase": th.shadow_max_limit_increase, "regression_margin": th.regression_margin,
             "stress_margin": th.stress_margin, "max_deadline_miss_rate": th.max_deadline_miss_rate,
             "max_reward_disagreement": th.max_reward_disagreement, "max_phase_disagreement": th.max_phase_disagreement,
             "max_return_misranking": th.max_return_misranking}
    bad = [f"thresholds.{k} = {v}" for k, v in rates.items() if not 0.0 <= v <= 1.0]
    if not -1.0 <= th.gain_lower_bound < 1.0:
        bad.append(f"thresholds.gain_lower_bound = {th.gain_lower_bound}")
    counts = {"eval_episodes": card.eval_episodes, "thresholds.regression_episodes": th.regression_episodes,
              "thresholds.shadow_episodes": th.shadow_episodes, "thresholds.regression_batch": th.regression_batch}
    bad += [f"{k} = {v}" for k, v in counts.items() if v < 1]
    bad += [f"thresholds.{k} = {getattr(th, k)}" for k in ("peak_force_n", "action_deadline_s", "support_radius_mm", "support_radius_rad",
                                                             "support_radius_n") if getattr(th, k) <= 0]
    weights = {k: v for k, v in to_dict(w).items() if isinstance(v, float) and k != "min_delta_v"}
    bad += [f"delta_v.{k} = {v}" for k, v in weights.items() if v < 0]
    if bad:
        refuse("out of range: " + ", ".join(bad))
    arms = validate_arms(card.arms)
    if arms:
        refuse("; ".join(arms))


_LATER_FIELDS = {"baseline_sha256": ""}


def card_hash(card: ExperimentCard) -> str:
    """SHA-256 of the card's content: everything but its signatures."""
    # Fields added after cards were signed count only when set, so earlier cards keep their hash.
    content = {k: v for k, v in to_dict(card).items()
               if k != "signatures" and not (k in _LATER_FIELDS and v == _LATER_FIELDS[k])}
    blob = json.dumps(content, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()


def signature_problems(card: ExperimentCard) -> list[str]:
    """One line per owner role without a valid signature over this card's content; [] when
    every owner the card names has signed this version with a key trusted for their role."""
    digest, out = card_hash(card), []
    for role in OWNER_ROLES:
        name = getattr(card.owners, role)
        mine = [s for s in card.signatures if s.role == role]
        why = [check_signature(CARD_PURPOSE, digest, s, role, name) for s in mine]
        if not mine:
            out.append(f"owners.{role} ({name}) has not signed")
        elif all(why):
            out.append(f"owners.{role} ({name}): {why[-1]}")
    return out


def sign_card_file(path: Path, role: str, key_file: Path | None = None, demo: bool = False) -> OwnerSignature:
    """Sign the card at `path` as its `role` owner and rewrite its signatures (the file's last
    section): that role's earlier signature is replaced, the others kept."""
    path = Path(path)
    card = load_card(path)
    if role not in OWNER_ROLES:
        raise ConfigError(f"unknown owner role {role!r} (one of {', '.join(OWNER_ROLES)})")
    sig = sign_digest(CARD_PURPOSE, card_hash(card), role, getattr(card.owners, role), owner_key(role, key_file, demo))
    kept = [s for s in card.signatures if s.role != role] + [sig]
    text = path.read_text()
    cut = text.find(_SIGNATURES_MARK)
    cut = cut if cut >= 0 else text.find("[[signatures]]")
    body = (text if cut < 0 else text[:cut]).rstrip("\n") + "\n\n"
    blocks = ["[[signatures]]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in to_dict(s).items()) for s in kept]
    path.write_text(body + _SIGNATURES_MARK + "\n".join(blocks))
    return sig


_SIGNATURES_MARK = "# -- owners' signatures (hil card sign): over the card's content hash; keep this section last --\n"
