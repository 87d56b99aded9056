"""Cartesian (operational-space) impedance control with gravity compensation.

τ = Jᵀ (K (x_target − x) − D ẋ) + g(q), with K, D diagonal in the world frame
(x, y, z, rx, ry, rz). Python runs once per 10 Hz control step; MuJoCo runs the
inner loop in C at every 2 ms physics step. How: six fixed tendons whose joint
coefficients are the rows of the TCP Jacobian J(q₀), re-linearized every control
step, so each tendon "length" is one task coordinate to first order, and a
position actuator on each tendon applies K·(ctrl − L) − D·L̇ along it, which maps
to joint torques through Jᵀ. Gravity compensation is MuJoCo's `gravcomp`, routed
through the actuators so the Panda torque limits clip it as on the real arm. A weak
joint spring towards the home posture, acting only along the Jacobian's null
direction, holds the redundant (elbow) direction without biasing the TCP.
"""

from __future__ import annotations

import mujoco
import numpy as np

from hil.config import ControllerConfig

__all__ = ["CartesianImpedance", "rotation_error"]


def rotation_error(target: np.ndarray, current: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """World-frame rotation vector (rad, shape (3,)) taking `current` to `target` (3×3 each)."""
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, (target @ current.T).ravel())
    vel = np.empty(3) if out is None else out
    mujoco.mju_quat2Vel(vel, quat, 1.0)
    return vel


class CartesianImpedance:
    """Writes the tendon Jacobian and actuator setpoints for a TCP pose target."""

    def __init__(self, model: mujoco.MjModel, site: str = "tcp", n_arm_joints: int = 7) -> None:
        self._m = model
        self._site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site)
        self._tendons = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TENDON, f"task{k}") for k in range(6)])
        self._acts = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, f"imp{k}") for k in range(6)])
        self._dofs = slice(0, n_arm_joints)  # the arm's joints are the first dofs
        # wrap_prm index of (tendon k, joint j) is tendon_adr[k] + j (built in joint order);
        # the model builds tendons and actuators contiguously, so slices suffice (fast path).
        prm = (model.tendon_adr[self._tendons][:, None] + np.arange(n_arm_joints)[None, :]).ravel()
        if not (np.all(np.diff(prm) == 1) and np.all(np.diff(self._acts) == 1)):
            raise ValueError("controller tendons/actuators must be contiguous in the model")
        self._prm = slice(int(prm[0]), int(prm[-1]) + 1)
        self._acts = slice(int(self._acts[0]), int(self._acts[-1]) + 1)
        self._home = np.zeros(n_arm_joints)
        self._err = np.empty(6)
        self._quat = np.empty(4)
        self._y = np.empty(6)
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))
        self.jacobian = np.zeros((6, n_arm_joints))  # last linearization, for Π_C's joint margin

    def set_gains(self, cfg: ControllerConfig, home_q: np.ndarray) -> None:
        """Apply stiffness/damping to the actuators and the null-space spring to the joints."""
        kp = np.array([cfg.stiffness_pos] * 3 + [cfg.stiffness_rot] * 3)
        kv = np.array([cfg.damping_pos] * 3 + [cfg.damping_rot] * 3)
        m = self._m
        m.actuator_gainprm[self._acts, 0] = kp
        m.actuator_biasprm[self._acts, 0] = 0.0
        m.actuator_biasprm[self._acts, 1] = -kp
        m.actuator_biasprm[self._acts, 2] = -kv
        m.actuator_ctrllimited[self._acts] = 0
        m.jnt_stiffness[self._dofs] = cfg.nullspace_stiffness
        self._home = np.asarray(home_q, dtype=float).copy()

    def command(self, data: mujoco.MjData, target_pos: np.ndarray, target_rot: np.ndarray) -> None:
        """Re-linearize at the current state and set the setpoint for a (3,) m / (3, 3) target."""
        m = self._m
        mujoco.mj_jacSite(m, data, self._jacp, self._jacr, self._site)
        jac = self.jacobian
        jac[:3] = self._jacp[:, self._dofs]
        jac[3:] = self._jacr[:, self._dofs]
        m.wrap_prm[self._prm] = jac.ravel()
        err = self._err
        np.subtract(target_pos, data.site_xpos[self._site], out=err[:3])
        mujoco.mju_mat2Quat(self._quat, (target_rot @ data.site_xmat[self._site].reshape(3, 3).T).ravel())
        mujoco.mju_quat2Vel(err[3:], self._quat, 1.0)
        q = data.qpos[self._dofs]
        data.ctrl[self._acts] = jac @ q + err
        # Null-space posture spring: its rest point is the current q moved towards home
        # only along the Jacobian's null space, Δ − Jᵀ(JJᵀ)⁻¹JΔ, so it pulls the elbow home
        # without biasing the TCP. (MuJoCo's Cholesky: a numpy solve costs 5× more here.)
        towards_home = self._home - q
        jjt = jac @ jac.T
        mujoco.mju_cholFactor(jjt, 1e-9)
        mujoco.mju_cholSolve(self._y, jjt, jac @ towards_home)
        m.qpos_spring[self._dofs] = q + towards_home - jac.T @ self._y
