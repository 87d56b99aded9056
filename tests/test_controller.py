"""The Cartesian impedance controller: tracking, gains from config, torque limits."""

import mujoco
import numpy as np

from hil.cell import state_slice
from hil.cell.check import check_tracking
from hil.cell.model import PANDA_TAU_MAX
from hil.config import CellConfig, ControllerConfig


def test_tracks_a_commanded_pose_within_1mm():
    result = check_tracking(CellConfig())
    assert result.ok, result.detail


def test_gains_come_from_config(make_env):
    soft = make_env(controller=ControllerConfig(stiffness_pos=800.0, damping_pos=60.0))
    stiff = make_env()
    assert soft.model.actuator_gainprm[0, 0] == 800.0
    assert stiff.model.actuator_gainprm[0, 0] == CellConfig().controller.stiffness_pos
    # A softer controller lags more on the same step command.
    lags = []
    for env in (soft, stiff):
        obs, _ = env.reset(seed=2)
        z0 = obs["state"][state_slice("tcp_pos")][2]
        obs, *_ = env.step(np.array([0, 0, 1.0, 0], np.float32))
        lags.append(0.01 - (obs["state"][state_slice("tcp_pos")][2] - z0))
    assert lags[0] > lags[1]


def test_joint_torques_stay_within_panda_limits(make_env):
    env = make_env()
    env.reset(seed=4)
    peak = np.zeros(7)
    for k in range(30):
        env.step(np.array([1.0, -1.0, -1.0 if k < 15 else 1.0, 1.0], np.float32))
        peak = np.maximum(peak, np.abs(env.data.qfrc_actuator[:7]))
    assert np.all(peak <= PANDA_TAU_MAX + 1e-6)
    assert peak.max() > 1.0  # the controller did work


def test_gravity_is_compensated_at_rest(make_env):
    env = make_env()
    obs, _ = env.reset(seed=7)
    start = obs["state"][state_slice("tcp_pos")].copy()
    for _ in range(20):
        obs, *_ = env.step(np.zeros(4, np.float32))
    drift = np.linalg.norm(obs["state"][state_slice("tcp_pos")] - start)
    assert drift < 5e-4
    assert mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_SENSOR, "wrist_force") >= 0


def test_open_loop_deltas_reach_the_commanded_pose(make_env):
    """Six 5 mm steps in x and 0.02 rad in yaw, then hold: the TCP settles on the sum (impedance steady state)."""
    env = make_env()
    obs, _ = env.reset(seed=11)
    start = obs["state"][state_slice("tcp_pos")].astype(float)
    yaw0 = float(obs["state"][state_slice("tcp_rotvec")][2])
    for k in range(30):
        a = np.array([0.5, 0.0, 0.0, 0.4], np.float32) if k < 6 else np.zeros(4, np.float32)
        obs, *_ = env.step(a)
    err = obs["state"][state_slice("tcp_pos")] - (start + np.array([0.03, 0.0, 0.0]))
    assert np.linalg.norm(err) < 1e-3
    assert abs(float(obs["state"][state_slice("tcp_rotvec")][2]) - (yaw0 + 0.12)) < 0.01
