"""The verdict rules, the ΔV ledger's arithmetic and the card's refusals, on
hand-built evidence: every path of `decide`, and one ledger computed by hand."""

from dataclasses import replace

import pytest

from hil.budgets.card import DEFAULT_CARD, load_card
from hil.budgets.ledger import Costs, block_costs, delta_v, feasibility
from hil.budgets.verdict import GATES, Evidence, decide
from hil.config import ConfigError

CARD = load_card(DEFAULT_CARD)
ALL_PASS = {g: {"pass": True, "detail": "ok"} for g in GATES}


def _arm(k, n, force=0.0, stops=0.0, seconds=5.0):
    return {"episodes": n, "successes": k, "rate": k / n, "peak_force_events_per_episode": force,
            "protective_stops_per_episode": stops, "mean_episode_s": seconds, "interventions_per_episode": 0.0}


def _evidence(base, cand, total=100.0, feasible=True, steps=20_000, gates=ALL_PASS, **kw):
    return Evidence(base, cand, {"total": total} if cand else None,
                    {"feasible": feasible, "best_delta_v": 50.0 if feasible else -5.0, "min_delta_v": 0.0},
                    train_steps=steps, planned_steps=20_000, gates=gates, **kw)


BASE, GOOD = _arm(140, 200), _arm(180, 200)


@pytest.mark.parametrize("evidence, verdict, needle", [
    (_evidence(_arm(190, 200), None), "NO_RL", "meets the KPI"),
    (_evidence(BASE, None, feasible=False), "NO_RL", "infeasible"),
    (_evidence(BASE, GOOD, total=-1.0), "NO_RL", "smaller than the cost"),
    (_evidence(BASE, GOOD, steps=4_000), "NO_RL", "coverage"),
    (_evidence(BASE, _arm(180, 150)), "NO_RL", "coverage"),  # fewer evaluated episodes than pre-registered
    (_evidence(BASE, _arm(150, 200)), "NO_RL", "misses the pre-registered"),
    (_evidence(BASE, GOOD, tampered=("eval/candidate/ep-000001.mcap",)), "NO_RL", "evidence changed"),
    (_evidence(BASE, GOOD, gates={**ALL_PASS, "stress": {"pass": False, "detail": "0.40 → 0.20"}}), "REVISE", "stress"),
    (_evidence(BASE, GOOD, gates={**ALL_PASS, "regression": {"pass": False, "detail": "nominal 1.00 → 0.10"}}),
     "REVISE", "regression"),
    (_evidence(BASE, GOOD, gates={**ALL_PASS, "shadow": {"pass": False, "detail": "2 stale"}}), "REVISE", "shadow"),
    (_evidence(BASE, GOOD, gates={**ALL_PASS, "support": {"pass": False, "detail": "40% outside"}}), "REVISE", "support"),
    (_evidence(BASE, GOOD, gates={k: v for k, v in ALL_PASS.items() if k != "shadow"}), "REVISE", "did not run"),
    (_evidence(BASE, GOOD), "PROMOTE", "bounded-trial card"),
])
def test_every_verdict_path(evidence, verdict, needle):
    card = replace(CARD, eval_episodes=200)
    got, reasons, changes = decide(card, evidence)
    assert got == verdict and any(needle in r for r in reasons), reasons
    assert bool(changes) == (verdict == "REVISE")  # REVISE, and only REVISE, names what to change
    if verdict == "REVISE":
        assert any(c.split(":")[0] in " ".join(reasons) for c in changes)


def test_the_ledger_matches_a_hand_computed_block():
    base = _arm(142, 200, force=0.50, stops=0.10, seconds=4.63)
    cand = _arm(173, 200, force=0.255, stops=0.05, seconds=3.69)
    # a supervised 20 000-step block: a 33.3 min shift; takeovers inside it; 10 min labelling; 132.3 reset min
    costs = block_costs({"supervisor": 1200.0, "labeling": 600.0, "reset": 4482.0}, True, 20_000, 0.1, 132.3,
                        4770.0, 2)
    assert costs == Costs(20_000 * 0.1 / 60, 0.0, 10.0, 132.3, 4770.0, 2)  # corrections inside the shift, reset once
    led = delta_v(CARD, base, cand, costs)
    w = CARD.delta_v
    by = {t["symbol"]: t["value"] for t in led["terms"]}
    assert by["ΔS"] == pytest.approx(w.success * (0.865 - 0.71))
    assert by["ΔI"] == pytest.approx(-w.interventions * ((0.255 + 0.05) - (0.50 + 0.10)))  # a fall is credited
    assert by["ΔI"] > 0 and by["ΔT"] == pytest.approx(-w.cycle_time * (3.69 - 4.63)) and by["ΔT"] > 0
    assert by["C_human"] == pytest.approx(-w.human * (20_000 * 0.1 / 60 + 10.0))
    assert by["C_reset"] == pytest.approx(-w.reset * 132.3)  # the reset role's 74.7 min are not in C_human
    assert by["C_exposure"] == pytest.approx(-w.exposure * 4770.0) and by["C_maint"] == pytest.approx(-w.maintenance * 2)
    assert led["total"] == pytest.approx(sum(by.values()))
    be = led["break_even"]
    assert w.success * be["success_gain"] + be["other_terms"] == pytest.approx(w.min_delta_v)
    assert be["other_terms"] > 0 and be["success_weight"] is None  # fewer unsafe events alone pay for the block
    costly = delta_v(CARD, base, cand, replace(costs, replaced_parts=100))  # 3 000 min of maintenance
    be = costly["break_even"]
    assert be["needed_from_success"] > 0
    assert be["success_weight"] * (0.865 - 0.71) + be["other_terms"] == pytest.approx(w.min_delta_v)


def test_feasibility_says_no_before_spending_when_even_a_perfect_candidate_cannot_pay():
    base = _arm(142, 200, seconds=4.6)
    ok = feasibility(CARD, base, 20_000, True, 0.1, 5.0)
    assert ok["feasible"] and ok["best_delta_v"] > 0
    cheap = replace(CARD, delta_v=replace(CARD.delta_v, success=100.0, interventions=20.0))  # the v3 weights
    bad = feasibility(cheap, base, 20_000, True, 0.1, 5.0)
    assert not bad["feasible"] and bad["best_delta_v"] < 0  # +29 of success cannot pay a 33-min shift


@pytest.mark.parametrize("edit, needle", [
    (('incident_logger = "cell safety owner (sim)"', 'incident_logger = ""'), "incident logging"),
    (('stop = "cell safety owner (sim)"', 'stop = ""'), "owners.stop"),
    (('failure_slice = "tight-offset"', 'failure_slice = "nope"'), "unknown failure_slice"),
    (('bins = ["tight"]', 'bins = ["huge"]'), "unknown bin"),
    (("kpi_success = 0.9", "kpi_success = 1.5"), "out of range"),
    (("shadow_episodes = 20", "shadow_episodes = 0"), "out of range"),
])
def test_a_card_that_cannot_support_a_decision_is_refused_with_one_line(tmp_path, edit, needle):
    text = DEFAULT_CARD.read_text()
    assert edit[0] in text
    (tmp_path / "card.toml").write_text(text.replace(edit[0], edit[1]))
    with pytest.raises(ConfigError, match=needle) as exc:
        load_card(tmp_path / "card.toml")
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize("name", ["default", "gym", "part-tolerance"])
def test_every_shipped_card_is_signed_over_its_current_content(name):
    """A new card field changes every card's content hash: the shipped cards are signed again."""
    from hil.budgets.card import DEFAULT_CARD, signature_problems

    assert signature_problems(load_card(DEFAULT_CARD.parent / f"{name}.toml")) == []
