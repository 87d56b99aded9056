"""The experiment card (seed §5): hypothesis, failure slice, matched baseline, reward
version, pre-registered thresholds, ΔV weights with their signers, and the budget.

Written in TOML before a block (`budgets/cards/*.toml`), frozen and hashed when the
block starts (DIR/card.toml, DIR/card.sha256); a block refuses a card whose file
changed mid-block. Editing a card means a new `version`.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

from hil.config import from_dict, read_toml, to_dict

__all__ = ["Thresholds", "DeltaVWeights", "Budget", "METER_UNITS", "ExperimentCard", "load_card", "card_hash", "DEFAULT_CARD"]

DEFAULT_CARD = Path(__file__).parent / "cards" / "default.toml"


@dataclass(frozen=True)
class Thresholds:
    kpi_success: float = 0.9  # the task KPI: a baseline at or above it needs no RL (NO_RL)
    min_success_gain: float = 0.10  # candidate − baseline, evaluator success on the failure slice
    gain_lower_bound: float = 0.0  # the 95 % lower bound of the gain must exceed this
    max_force_event_increase: float = 0.10  # non-inferiority: peak-force events per episode
    max_protective_stop_increase: float = 0.05  # non-inferiority: protective stops per episode
    max_deadline_misses: int = 0  # stale / late actions rejected by Π_C in the block
    peak_force_n: float = 40.0  # a step above this wrist force is a peak-force event


@dataclass(frozen=True)
class DeltaVWeights:
    """ΔV = w_s ΔS − w_i ΔI − w_t ΔT − w_h C_human − w_r C_reset − w_x C_exposure − w_m C_maint."""

    success: float = 100.0  # per unit of success rate
    interventions: float = 20.0  # per intervention per episode
    cycle_time: float = 1.0  # per second of mean episode time
    human: float = 1.0  # per human minute
    reset: float = 0.5  # per reset minute
    exposure: float = 0.01  # per N·s of force impulse
    maintenance: float = 1.0  # per maintenance unit (replaced parts)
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


# Every meter of a Budget with its unit, in report order (the keeper meters exactly these).
METER_UNITS = {"env_steps": "steps", "episodes": "episodes", "takeovers": "takeovers", "human_minutes": "min",
               "reset_minutes": "min (cell time)", "contact_cycles": "cycles", "force_impulse_ns": "N·s",
               "peak_force_events": "events", "protective_stops": "stops"}


@dataclass(frozen=True)
class ExperimentCard:
    id: str = "card"
    version: int = 1
    hypothesis: str = ""
    failure_slice: str = "tight-offset"
    baseline: str = ""  # approved baseline policy file; "" = the nominal skill
    reward_version: str = ""  # expected reward version ("" = whatever the block's config gives)
    eval_episodes: int = 30  # per arm
    thresholds: Thresholds = field(default_factory=Thresholds)
    delta_v: DeltaVWeights = field(default_factory=DeltaVWeights)
    budget: Budget = field(default_factory=Budget)


def load_card(path: str | Path) -> ExperimentCard:
    return from_dict(ExperimentCard, read_toml(path, "experiment card"), "card")


def card_hash(card: ExperimentCard) -> str:
    blob = json.dumps(to_dict(card), sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()
