"""The ΔV ledger, term by term with its inputs and units, the feasibility check
before any training, and the break-even of a finished block.

    ΔV = w_s ΔS − w_i ΔI − w_t ΔT − w_h C_human − w_r C_reset − w_x C_exposure − w_m C_maint − w_c C_compute

ΔS, ΔI and ΔT are baseline → candidate changes at evaluation (unassisted, the same seeds):
ΔS in success rate, ΔI in interventions + peak-force events + protective stops per
episode (a fall is credited), ΔT in seconds per episode. The costs are what the block
spent: C_human is skilled human time without overlap — the supervision shift (the whole
training cell time when a supervisor watches), corrections only where they fall outside
that shift, and labelling; C_reset is the reset ledger's minutes, counted once (the reset
role's minutes are not in C_human); C_exposure the training force impulse; C_maint the
parts replaced plus the route's recurring upkeep (card `arms.maintenance`, engineer-minutes
per quarter at the human weight); C_compute the route's compute wall-clock. Every arm of the attribution
table (`hil.budgets.arms.table`) gets the same ledger against the same baseline.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from hil.budgets.card import ExperimentCard, minutes_by_budget_role

__all__ = ["Costs", "costs_of", "sum_costs", "arm_events", "delta_v", "feasibility", "break_even", "block_costs"]

@dataclass(frozen=True)
class Costs:
    """What a block spent, in the ledger's units."""

    supervision_min: float  # the supervision shift (cell time)
    correction_min: float  # corrections outside the shift (0 when a supervisor watched the whole shift)
    labelling_min: float
    reset_min: float  # the reset ledger's minutes (cell time), once
    impulse_ns: float  # training force impulse, N·s
    replaced_parts: int
    cell_min: float = 0.0  # cell time outside training (probes, demo recording), charged at the reset weight
    compute_min: float = 0.0  # compute wall-clock of the route (training, search, offline fitting)
    maintenance_min: float = 0.0  # recurring upkeep of the route's fix, engineer-minutes per quarter

    @property
    def human_min(self) -> float:
        return self.supervision_min + self.correction_min + self.labelling_min


def costs_of(d: dict) -> Costs:
    """A Costs from its dict (an arm record); the older name `probe_min` reads as `cell_min`."""
    d = dict(d)
    if "probe_min" in d:
        d["cell_min"] = d.get("cell_min", 0.0) + d.pop("probe_min")
    known = {f.name for f in fields(Costs)}
    return Costs(**{k: v for k, v in d.items() if k in known})


def sum_costs(*parts: Costs) -> Costs:
    """Term by term: a route's own costs plus the collection costs of the data it used."""
    return Costs(*(sum(getattr(p, f.name) for p in parts) for f in fields(Costs)))


def block_costs(human_s_by_role: dict[str, float], supervised: bool, train_steps: int, period_s: float,
                reset_minutes: float, impulse_ns: float, replaced_parts: int, compute_min: float = 0.0,
                rest_min: float = 0.0) -> Costs:
    """Costs from the block's records: human seconds by role, the training steps (cell time);
    a supervising person's rests (`rest_min`, fatigue) are paid as part of the shift."""
    shift_min = train_steps * period_s / 60.0 + rest_min if supervised else 0.0
    by_role = minutes_by_budget_role(human_s_by_role)  # the reset role is C_reset's, not counted here
    correction_min = by_role["correction"]
    if supervised:  # corrections happen inside the shift the supervisor is already paid for
        correction_min = max(0.0, correction_min - shift_min)
    return Costs(shift_min, correction_min, by_role["labeling"], reset_minutes, impulse_ns, replaced_parts,
                 compute_min=compute_min)


def arm_events(arm: dict) -> float:
    """Interventions and unsafe events per episode of an evaluated arm."""
    return (arm.get("interventions_per_episode", 0.0) + arm["peak_force_events_per_episode"]
            + arm["protective_stops_per_episode"])


def _term(name: str, symbol: str, weight: float, weight_unit: str, value: float, value_unit: str,
          sign: float, inputs: str) -> dict:
    return {"term": name, "symbol": symbol, "weight": weight, "weight_unit": weight_unit, "input": value,
            "input_unit": value_unit, "value": sign * weight * value, "inputs": inputs}


def delta_v(card: ExperimentCard, base: dict, cand: dict, costs: Costs) -> dict:
    """Every term with its weight, input and units; the total; the signed minimum."""
    w = card.delta_v
    ds = cand["rate"] - base["rate"]
    di = arm_events(cand) - arm_events(base)
    dt = cand["mean_episode_s"] - base["mean_episode_s"]
    u = w.unit
    terms = [
        _term("success", "ΔS", w.success, f"{u} per unit success rate", ds, "success rate", +1,
              f"candidate {cand['rate']:.3f} − baseline {base['rate']:.3f}"),
        _term("interventions and unsafe events", "ΔI", w.interventions, f"{u} per event/episode", di,
              "events per episode", -1, f"candidate {arm_events(cand):.3f} − baseline {arm_events(base):.3f} "
                                        "(interventions + peak-force events + protective stops)"),
        _term("cycle time", "ΔT", w.cycle_time, f"{u} per s", dt, "s per episode", -1,
              f"candidate {cand['mean_episode_s']:.2f} − baseline {base['mean_episode_s']:.2f}"),
        _term("human time", "C_human", w.human, f"{u} per min", costs.human_min, "min", -1,
              f"supervision {costs.supervision_min:.1f} + corrections outside it {costs.correction_min:.1f} "
              f"+ labelling {costs.labelling_min:.1f}"),
        _term("reset labour", "C_reset", w.reset, f"{u} per min", costs.reset_min + costs.cell_min, "min (cell time)",
              -1, "the reset ledger's minutes, once" + (f", + cell time outside training {costs.cell_min:.1f}"
                                                       if costs.cell_min else "")),
        _term("hardware exposure", "C_exposure", w.exposure, f"{u} per N·s", costs.impulse_ns, "N·s", -1,
              "training force impulse"),
        _term("maintenance", "C_maint", 1.0, f"(w_m {w.maintenance:g} per part, w_h {w.human:g} per upkeep min)",
              w.maintenance * costs.replaced_parts + w.human * costs.maintenance_min, u, -1, f"{costs.replaced_parts} parts replaced × {w.maintenance:g} + the route's upkeep "
                     f"{costs.maintenance_min:.0f} min per quarter × {w.human:g}"),
        _term("compute", "C_compute", w.compute, f"{u} per min", costs.compute_min, "min (wall-clock)", -1,
              "training, search or fitting wall-clock"),
    ]
    total = sum(t["value"] for t in terms)
    return {"terms": terms, "total": total, "min_delta_v": w.min_delta_v, "unit": u, "horizon": w.horizon,
            "signed_by": list(w.signed_by), "costs": asdict(costs), "break_even": break_even(card, terms, ds)}


def break_even(card: ExperimentCard, terms: list[dict], ds: float) -> dict:
    """The success gain, and the success weight, at which ΔV would equal the signed minimum.
    When the other terms alone clear it (`need` ≤ 0) no success weight is needed: None."""
    w = card.delta_v
    rest = sum(t["value"] for t in terms if t["symbol"] != "ΔS")
    need = w.min_delta_v - rest  # what the success term must bring
    return {"success_gain": need / w.success if w.success > 0 else None,
            "success_weight": need / ds if ds > 0 and need > 0 else None,
            "other_terms": rest, "needed_from_success": need}


def feasibility(card: ExperimentCard, base: dict, planned_steps: int, supervised: bool, period_s: float,
                auto_reset_s: float) -> dict:
    """The best ΔV the card allows before any training: candidate success 1.0 with no unsafe
    events, no cycle-time change, against the least the planned block must cost — the
    supervision shift of its planned steps and one automatic reset per baseline-length episode."""
    w = card.delta_v
    episodes = planned_steps * period_s / max(period_s, base["mean_episode_s"])
    costs = Costs(planned_steps * period_s / 60.0 if supervised else 0.0, 0.0, 0.0,
                  episodes * auto_reset_s / 60.0, 0.0, 0)
    best = (w.success * (1.0 - base["rate"]) + w.interventions * arm_events(base)
            - w.human * costs.human_min - w.reset * costs.reset_min)
    return {"best_delta_v": best, "min_delta_v": w.min_delta_v, "feasible": best > w.min_delta_v,
            "planned_steps": planned_steps, "planned_costs": asdict(costs),
            "assumes": "candidate success 1.0, no unsafe events, no cycle-time change; least costs of the plan"}
