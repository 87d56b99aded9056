"""The budget keeper halts a block when any meter reaches its limit, with every actor at
most one control step past it, records closed and readable, the learner stopped."""

from dataclasses import replace
from pathlib import Path

import pytest

from hil.block_summary import count_mcap_steps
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
