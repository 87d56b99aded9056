"""Contract checks of the insertion cell: env checker, determinism, spaces, calibration, cameras."""

import gymnasium as gym
import numpy as np
import pytest

import hil.cell
from hil.cell import ENV_ID, STATE_DIM, state_slice
from hil.cell.check import check_api, check_determinism, snapshot
from hil.config import CameraConfig, CellConfig


def test_env_checker_passes_with_cameras():
    result = check_api(CellConfig())
    assert result.ok, result.detail


def test_seeded_reset_is_bitwise_identical_whatever_ran_before():
    assert check_determinism(CellConfig(slice="tight-offset")).ok


def test_seeded_reset_direct(make_env):
    a, b = make_env(), make_env()
    first = snapshot(a, a.reset(seed=5)[0])
    b.reset(seed=6)
    for _ in range(10):
        b.step(np.array([0.5, -0.5, -1.0, 1.0], np.float32))
    b.reset()
    assert snapshot(b, b.reset(seed=5)[0]) == first
    assert snapshot(b, b.reset(seed=6)[0]) != first


def test_registered_id_and_spaces():
    env = gym.make(ENV_ID, slice="tight")
    try:
        obs, info = env.reset(seed=0)
        assert env.observation_space["state"].shape == (STATE_DIM,)
        assert obs["state"].dtype == np.float32
        assert env.action_space.shape == (4,)
        assert info["params"].slice == "tight"
        obs, reward, term, trunc, info = env.step(env.action_space.sample())
        rec = info["record"]
        assert isinstance(info["is_success"], bool)
        assert rec.reward_terms.total == pytest.approx(reward)
    finally:
        env.close()


def test_policy_sees_estimate_not_truth(make_env):
    env = make_env(slice="tight-offset", calibration_epoch_episodes=3)
    errors = []
    for ep in range(6):
        obs, info = env.reset(seed=100) if ep == 0 else env.reset()
        est = obs["state"][state_slice("fixture_estimate")]
        true = np.array(info["params"].fixture_pose)
        errors.append(tuple(np.round(est - true, 6)))
        assert not np.allclose(est, true, atol=1e-5)
    # one error per calibration epoch of 3 episodes; a new epoch draws a new error
    assert errors[0] == errors[1] == errors[2]
    assert errors[3] == errors[4] == errors[5]
    assert errors[0] != errors[3]


def test_bad_actions_raise(make_env):
    env = make_env()
    env.reset(seed=0)
    with pytest.raises(ValueError):
        env.step(np.array([np.nan, 0, 0, 0]))
    with pytest.raises(ValueError):
        env.step(np.zeros(3))


def test_unknown_slice_or_camera_is_a_clear_error():
    from hil.config import ConfigError

    with pytest.raises(ConfigError, match="unknown slice"):
        hil.cell.InsertionCellEnv(CellConfig(slice="nope"))
    with pytest.raises(ValueError, match="unknown camera"):
        hil.cell.InsertionCellEnv(CellConfig(cameras=CameraConfig(names=("top",))))


def test_cameras_render_the_scene(make_env):
    env = make_env(cameras=CameraConfig(names=("front", "wrist")))
    obs, _ = env.reset(seed=1)
    for cam in ("front", "wrist"):
        img = obs[cam]
        assert img.shape == (64, 64, 3) and img.dtype == np.uint8
        assert img.std() > 5  # not a blank frame
    moved, *_ = env.step(np.array([1.0, 1.0, 1.0, 0.0], np.float32))
    assert not np.array_equal(moved["wrist"], obs["wrist"])


def test_protective_stop_latches_and_holds(make_env):
    env = make_env()
    env.reset(seed=0)
    env.protective_stop("test")
    before = env.safety_context().tcp_pos
    _, _, term, _, info = env.step(np.ones(4, np.float32))
    assert term and info["record"].protective_stop and info["record"].stop_reason == "test"
    assert env.stopped and env.stop_reason == "test"  # the Cell protocol reports the latch
    assert np.linalg.norm(env.safety_context().tcp_pos - before) < 2e-3
    assert not info["is_success"] and info["record"].verdict.reason == "protective stop"
    assert info["record"].reward_terms.protective_stop == 1.0


def test_protective_stop_costs_its_reward_weight(make_env):
    from hil.config import RewardWeights

    free, charged = make_env(), make_env(reward=RewardWeights(protective_stop=5.0))
    totals = []
    for env in (free, charged):
        env.reset(seed=3)
        env.protective_stop("test")
        _, reward, *_ = env.step(np.zeros(4, np.float32))
        totals.append(reward)
    assert totals[1] == pytest.approx(totals[0] - 5.0)


@pytest.mark.parametrize("slice_name", ["tight-offset", "tight"])
def test_collision_midphase_never_culls_a_rewritten_wall(make_env, slice_name):
    """The walls move with each episode's clearance; the midphase's boxes must follow them.

    The same nominal-skill episodes with MuJoCo's midphase on and off must touch the walls
    alike: any culled wall contact would change the trajectory.
    """
    import mujoco

    from hil.cell.skill import NominalSkill

    on, off = make_env(slice=slice_name), make_env(slice=slice_name)
    off.model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_MIDPHASE)
    touched = 0
    for seed in range(4):
        trajectories = []
        for env in (on, off):
            obs, _ = env.reset(seed=seed)
            skill = NominalSkill(env.cfg.action, env.cfg.skill)
            states = []
            for _ in range(120):
                obs, _, terminated, truncated, _ = env.step(skill.act(obs["state"]))
                states.append(obs["state"].copy())
                touched += int(env.data.ncon > 0)
                if terminated or truncated:
                    break
            trajectories.append(np.array(states))
        assert trajectories[0].shape == trajectories[1].shape and np.array_equal(*trajectories), seed
    assert touched > 0  # the episodes reached the walls
