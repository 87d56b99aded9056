"""The budget keeper halts a block when any meter reaches its limit, with every actor at
most one control step past it, records closed and readable, the learner stopped."""

from dataclasses import replace
from pathlib import Path

import pytest

from hil.records import count_mcap_steps
from hil.budgets.card import DEFAULT_CARD, load_card
from hil.config import load_config
from inproc import run_in_process_block

BIG = dict(env_steps=10**6, episodes=10**6, takeovers=10**6, human_minutes=1e9, reset_minutes=1e9,
           contact_cycles=10**6, force_impulse_ns=1e9, peak_force_events=10**6, protective_stops=10**6)

CASES = {  # meter: (its limit, extra config)
    "env_steps": (50, []),
    "episodes": (3, []),
    "takeovers": (1, ["cell.slice=tight-offset", "actor.mode=nominal", "operator.mode=scripted"]),
    "human_minutes": (0.2, ["operator.mode=scripted"]),  # the supervision shift: 12 s of cell time
    "reset_minutes": (0.4, []),  # task resets of 8 s each
    "contact_cycles": (3, ["cell.slice=tight-offset"]),
    "force_impulse_ns": (15.0, ["cell.slice=tight-offset"]),
    "peak_force_events": (3, ["cell.slice=tight-offset"]),
    "protective_stops": (1, ['resets.schedule=["2:force_spike"]']),
}


@pytest.mark.slow
@pytest.mark.parametrize("meter", list(CASES))
def test_a_meter_at_its_limit_halts_the_block_within_one_step(meter, tmp_path: Path):
    limit, extra = CASES[meter]
    base = load_card(DEFAULT_CARD)
    card = replace(base, budget=replace(base.budget, **{**BIG, meter: limit}),
                   thresholds=replace(base.thresholds, peak_force_n=15.0))
    cfg = load_config(overrides=["cell.slice=nominal", "actor.mode=residual", "learner.warmup_transitions=50",
                                 "learner.utd=1", "learner.batch_size=32", "learner.hidden=[32, 32]", *extra])
    counters, statuses = run_in_process_block(cfg, tmp_path, [("a0", tmp_path / "a0", 2000, 0)], card=card)
    keeper = run_in_process_block.keeper
    assert keeper["halt"] is not None and keeper["halt"]["meter"] == meter, keeper["halt"]
    assert keeper["halt"]["used"] >= limit
    assert 0 <= keeper["overshoot_steps"]["a0"] <= 1  # at most one control step past the limit
    st = statuses[0]
    assert st["halted"] and st["metered_ticks"] < 2000
    steps, episodes, closed = count_mcap_steps(tmp_path / "a0")
    assert closed == episodes and steps == st["metered_ticks"]  # every record closed and readable
    assert counters["received"] + st["quarantined_steps"] + st["estop_steps"] == steps  # nothing lost


@pytest.mark.slow
def test_an_actor_that_joins_after_the_halt_learns_of_it_and_holds(tmp_path: Path):
    # A second actor that starts late (a slow start-up on a loaded machine) subscribes after the
    # halt was published: the keeper must answer its first step charge with the halt, not
    # leave it waiting for an acknowledgement that never comes.
    base = load_card(DEFAULT_CARD)
    card = replace(base, budget=replace(base.budget, **{**BIG, "env_steps": 40}))
    cfg = load_config(overrides=["cell.slice=nominal", "actor.mode=residual", "learner.warmup_transitions=50",
                                 "learner.utd=1", "learner.batch_size=32", "learner.hidden=[32, 32]"])
    actors = [("a0", tmp_path / "a0", 2000, 0), ("a1", tmp_path / "a1", 2000, 1)]
    counters, statuses = run_in_process_block(cfg, tmp_path, actors, card=card)  # a1 runs after a0 has halted
    keeper = run_in_process_block.keeper
    used = {m["meter"]: m["used"] for m in keeper["meters"]}
    assert keeper["halt"]["meter"] == "env_steps" and 40 <= used["env_steps"] <= 41
    assert all(st["halted"] for st in statuses)
    assert statuses[1]["metered_ticks"] <= 1 and keeper["overshoot_steps"]["a1"] <= 1
    assert "a1" not in keeper["metered_ticks"]  # its one step past the halt is overshoot, not metered
    steps, episodes, closed = count_mcap_steps(tmp_path / "a1")
    assert closed == episodes and steps <= 1  # the late actor's record is closed and readable


def test_a_resent_step_charge_is_metered_once():
    from hil.budgets.keeper import BudgetKeeper
    from hil.events import StepCharge

    keeper = BudgetKeeper(replace(load_card(DEFAULT_CARD).budget, env_steps=3), peak_force_n=15.0)
    charge = [StepCharge("a0", tick, 1, tick, 0.1, 0.0, False, False, False) for tick in (1, 2, 3)]
    for rec in (charge[0], charge[0], charge[1], charge[1], charge[1]):
        assert keeper.charge(rec) is None
    assert keeper.used["env_steps"] == 2 and keeper.metered["a0"] == 2
    assert keeper.charge(charge[2]) is not None and keeper.used["env_steps"] == 3
    assert keeper.charge(charge[2]) is None and keeper.overshoot() == {"a0": 0}


def test_a_step_charge_lost_before_the_keeper_listens_is_resent_and_metered():
    import threading

    from hil.actors.metering import MeterLink
    from hil.budgets.keeper import run_keeper
    from hil.keys import Keys
    from hil.transport import Bus

    bus = Bus()
    cfg = load_config()
    base = load_card(DEFAULT_CARD)
    card = replace(base, budget=replace(base.budget, **BIG))
    link = MeterLink("a0", bus.transport(), Keys(cfg.transport.block), 0.1, False, timeout_s=10.0, resend_s=0.3)
    assert link.wait_turn(lambda: False)
    link.charge(1, 1, 0.0, False)  # nobody listens yet: this charge is lost
    stop = {"v": False}
    result = {}
    keeper = threading.Thread(target=lambda: result.setdefault("s", run_keeper(cfg, card, None, bus=bus,
                                                                              stop=lambda: stop["v"])))
    keeper.start()
    try:
        assert link.wait_turn(lambda: False)  # the resend reached the keeper, which metered it
        assert link.resent >= 1 and link.metered == 1
    finally:
        stop["v"] = True
        keeper.join(timeout=10)
    assert result["s"]["meters"][0] == {"meter": "env_steps", "used": 1, "limit": BIG["env_steps"], "unit": "steps"}


def test_steps_recorded_after_the_last_status_snapshots_are_neither_run_again_nor_left_unmetered(tmp_path: Path):
    # A full disk can fail the actor's and the keeper's status writes while an episode's record
    # still closes. The records are the truth: the next incarnation must not run those steps
    # again past its quota, and the keeper must meter them when the actor's ticks skip ahead.
    base = load_card(DEFAULT_CARD)
    card = replace(base, budget=replace(base.budget, **BIG))
    cfg = load_config(overrides=["cell.slice=nominal", "actor.mode=residual", "learner.warmup_transitions=50",
                                 "learner.utd=1", "learner.batch_size=32", "learner.hidden=[32, 32]"])
    run_in_process_block(cfg, tmp_path, [("a0", tmp_path / "a0", 60, 0)], card=card)
    assert count_mcap_steps(tmp_path / "a0")[0] == 60
    (tmp_path / "a0" / "status.json").unlink()  # as if no snapshot of either had been written
    (tmp_path / "keeper" / "status.json").unlink()
    counters, statuses = run_in_process_block(cfg, tmp_path, [("a0", tmp_path / "a0", 90, 0)], card=card)
    steps, episodes, closed = count_mcap_steps(tmp_path / "a0")
    assert steps == 90 and closed == episodes  # 30 more, not 90 more
    assert statuses[0]["steps"] == 90 and statuses[0]["unsnapshotted_steps"] == 60
    used = {m["meter"]: m["used"] for m in run_in_process_block.keeper["meters"]}
    assert used["env_steps"] == 90  # the 60 the lost snapshot had metered, counted at the skip
