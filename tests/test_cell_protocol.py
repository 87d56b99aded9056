"""The cell's public protocol (hil.cell.protocol.Cell): the insertion cell and a stand-in both
implement it, and faults, resets and the actor run against either through it alone."""

from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest

from hil import ENV_ID
from hil.actors.compose import BaseSource
from hil.actors.loop import ActorLoop, NextFeatures
from hil.actors.reset_side import ResetSide
from hil.actors.slot import PolicySlot
from hil.cell import Cell, InsertionCellEnv, NominalSkill, cell_of
from hil.cell.layout import FIXTURE_ESTIMATE, wrist_force_n
from hil.config import CellConfig, load_config
from hil.safety import SafetyLayer
from standin_cell import StandInCell


def test_both_cells_implement_the_protocol_and_cell_of_finds_it_behind_wrappers():
    env = gym.make(ENV_ID, config=CellConfig())
    try:
        assert isinstance(env.unwrapped, Cell) and cell_of(env) is env.unwrapped
        assert isinstance(StandInCell(), Cell)
        assert cell_of(gym.make("CartPole-v1")) is None
    finally:
        env.close()


def test_the_insertion_cells_perturbations_act_on_what_the_cell_shows(make_env):
    env = make_env(cameras=replace(CellConfig().cameras, names=("front",)))
    obs, _ = env.reset(seed=3)
    before = obs["state"][FIXTURE_ESTIMATE].copy()
    env.shift_estimate(0.003)
    obs, *_ = env.step(np.zeros(4, np.float32))
    assert obs["state"][FIXTURE_ESTIMATE][0] == pytest.approx(before[0] + 0.003, abs=1e-6)
    assert env.estimate[0] == pytest.approx(env.calibrated_estimate[0] + 0.003, abs=1e-9)
    frame = env.recapture()["front"]
    env.scale_lights(0.5)
    assert env.recapture()["front"].mean() < frame.mean()
    env.scale_lights(1.0)
    env.shift_cameras(np.full((env.n_cameras, 3), 0.015))
    assert not np.array_equal(env.recapture()["front"], frame)
    env.push_peg((250.0, 0.0, 0.0))
    obs, *_ = env.step(np.zeros(4, np.float32))
    env.clear_perturbations()
    assert not env.stopped or env.stop_reason


def _stand_in_actor(fault: str):
    cfg = load_config(overrides=["actor.mode=nominal", f"resets.schedule=['1:{fault}']",
                                 "resets.adjudication_wall_s=0.0"])
    env = StandInCell(start_height_m=0.15)  # a long approach: every fault fires before the insertion
    safety = SafetyLayer(cfg.cell.safety)
    base = BaseSource("nominal", NominalSkill(cfg.cell.action, cfg.cell.skill))
    loop = ActorLoop("s0", env, cfg.actor, safety, base, PolicySlot(25, 4, 1 << 20), seed=0)
    resets = ResetSide("s0", cfg, env, cell_of(env), loop.events, seed=0)
    loop.attach([NextFeatures(loop), resets])
    return loop, env, resets


@pytest.mark.parametrize("fault, state, call", [
    ("calibration_drift", "camera_fault", "shift_estimate"),
    ("force_spike", "protective_stop", "push_peg"),
    ("reward_ambiguity", "reward_ambiguity", None),
])
def test_faults_and_resets_run_on_the_stand_in_through_the_protocol(fault, state, call):
    loop, env, resets = _stand_in_actor(fault)
    record = loop.run_episode(1, 0)
    assert record.reset_state == state, (record, resets.records)
    assert resets.records[-1].owner  # the reset table's owner ran the procedure
    if call:
        assert call in env.calls
    loop.run_episode(2, None)  # the next episode starts from the reset the procedure ran
    assert resets.records[-1].state == "task_reset" and len(resets.records) == 2


def test_the_stand_in_reports_force_in_the_named_state_field():
    env = StandInCell()
    env.reset(seed=0)
    env.push_peg((0.0, 0.0, 40.0))
    obs, *_ = env.step(np.zeros(4, np.float32))
    assert wrist_force_n(obs["state"]) == pytest.approx(40.0)
    assert isinstance(InsertionCellEnv, type)
