"""What a reset writes into the insertion cell's MuJoCo model and data, as a mixin of
`InsertionCellEnv`: the episode's parameters (walls for the clearance, fixture pose, the part in
the gripper, friction, stiffness, mass, delays, the fixture estimate) and the arm's start pose in
the initial-state bin (damped least-squares IK, the F/T sensor tared in free space)."""

from __future__ import annotations

import math

import mujoco
import numpy as np

from hil.cell.controller import rotation_error
from hil.cell.layout import FIXTURE_ESTIMATE
from hil.cell.model import PANDA_Q_HOME, fixture_wall_layout
from hil.cell.randomization import CellParams

__all__ = ["CellPlacement", "COMPILED_CLEARANCE", "peg_down"]

COMPILED_CLEARANCE = 0.001  # m: the hole the model is compiled with; resets rewrite the walls
_IK_DAMPING = 1e-6 * np.eye(6)


def peg_down(yaw: float) -> np.ndarray:
    """Rz(yaw) @ R_DOWN (3, 3), written out (this runs every control step)."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])


class CellPlacement:
    """Needs from the env: model, data, geometry, cfg, controller, params, np_random, n_substeps,
    _walls, _fixture_body, _fixture_bvh(0), _peg_body, _peg_geom, _peg_geom_pos0/quat0, _peg_bvh(0),
    _flange_mass, _peg_body_mass, _peg_inertia_nominal, _correction, _state, _tcp. Sets what the
    step reads: _delay_sub, _capture_sub, _marks, _estimate, _hole_mouth, _footprint_half,
    _part_askew, _target_pos, _target_yaw, _tare."""

    def _apply_params(self, p: CellParams) -> None:
        m = self.model
        layout = fixture_wall_layout(self.geometry, p.clearance)
        for gid, (_, pos, size, _) in zip(self._walls, layout):
            m.geom_pos[gid] = pos
            m.geom_size[gid] = size
            m.geom_rbound[gid] = float(np.linalg.norm(size))
            m.geom_aabb[gid] = (0.0, 0.0, 0.0, *size)
        # Every wall moves or grows by at most the half-clearance's change: a box widened by it
        # on each of its axes holds the wall wherever the clearance put it.
        shift = abs(p.clearance - COMPILED_CLEARANCE) / 2
        boxes = self._fixture_bvh0.copy()  # (nodes, 6): centre, half-sizes in the body's frame
        boxes[:, 3:] += shift
        m.bvh_aabb[self._fixture_bvh] = boxes
        m.body_pos[self._fixture_body] = (p.fixture_pose[0], p.fixture_pose[1], 0.0)
        m.body_quat[self._fixture_body] = (math.cos(p.fixture_pose[2] / 2), 0.0, 0.0, math.sin(p.fixture_pose[2] / 2))
        # The part in the gripper: shifted and turned about the peg's axis (the TCP's z). The TCP
        # site, the state and the controller stay in the gripper's frame, as on a real cell.
        ox, oy, oyaw = p.part_offset
        self._part_askew = any(p.part_offset)
        m.geom_pos[self._peg_geom] = self._peg_geom_pos0 + (ox, oy, 0.0)
        m.geom_quat[self._peg_geom] = ((math.cos(oyaw / 2), 0.0, 0.0, math.sin(oyaw / 2)) if oyaw
                                       else self._peg_geom_quat0)
        box = self._peg_bvh0.copy()  # centre (3,), half-sizes (3,) in the peg body's frame
        if self._part_askew:
            reach = abs(math.cos(oyaw)) + abs(math.sin(oyaw))
            box[:3] += (ox, oy, 0.0)
            box[3:5] = self._peg_bvh0[3:5] * reach
        m.bvh_aabb[self._peg_bvh] = box
        m.geom_friction[self._walls, 0] = p.friction
        m.geom_friction[self._peg_geom, 0] = p.friction
        m.geom_solref[self._walls, 0] = p.contact_stiffness
        m.geom_solref[self._peg_geom, 0] = p.peg_compliance
        total = self._flange_mass + p.mass
        m.body_mass[self._peg_body] = total
        m.body_inertia[self._peg_body] = self._peg_inertia_nominal * (total / self._peg_body_mass)
        # Gravity compensation knows only the nominal mass, as a real controller would.
        m.body_gravcomp[self._peg_body] = self._peg_body_mass / total
        self._delay_sub = min(self.n_substeps, round(p.actuator_delay_ms / 1000.0 / self.cfg.physics_dt))
        latency_sub = round(p.camera_latency_ms / 1000.0 / self.cfg.physics_dt)
        self._capture_sub = max(0, self.n_substeps - latency_sub)
        cams = bool(self.cfg.cameras.names)
        self._marks = sorted({self._delay_sub, self._capture_sub if cams else 0, self.n_substeps})
        # Constant within an episode: what the state shows of the fixture, and where the hole is.
        ex, ey, eyaw = (e - c for e, c in zip(p.fixture_estimate, self._correction))
        self._state[FIXTURE_ESTIMATE] = (ex, ey, eyaw)
        self._estimate = (ex, ey, math.cos(eyaw), math.sin(eyaw), eyaw)
        self._hole_mouth = (p.fixture_pose[0], p.fixture_pose[1], self.geometry.hole_depth)
        self._footprint_half = (self.geometry.peg_side + p.clearance) / 2 + self.geometry.chamfer

    def _place_arm(self) -> None:
        """Reset physics and put the TCP in the initial-state bin by damped least-squares IK."""
        m, d, cfg = self.model, self.data, self.cfg
        mujoco.mj_resetData(m, d)
        hx, hy, _ = self.params.fixture_pose  # type: ignore[union-attr]
        rng = self.np_random
        start = np.array([
            hx + rng.uniform(-cfg.start_offset_xy, cfg.start_offset_xy),
            hy + rng.uniform(-cfg.start_offset_xy, cfg.start_offset_xy),
            self.geometry.hole_depth + rng.uniform(*cfg.start_height),
        ])
        yaw = float(rng.uniform(-cfg.start_yaw, cfg.start_yaw))
        rot = peg_down(yaw)
        d.qpos[:7] = PANDA_Q_HOME
        jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        for _ in range(60):
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)  # the Jacobian needs the com-based dof frames
            err = np.concatenate([start - d.site_xpos[self._tcp], rotation_error(rot, d.site_xmat[self._tcp].reshape(3, 3))])
            if np.max(np.abs(err)) < 1e-7:
                break
            mujoco.mj_jacSite(m, d, jacp, jacr, self._tcp)
            jac = np.vstack([jacp[:, :7], jacr[:, :7]])
            dq = jac.T @ np.linalg.solve(jac @ jac.T + _IK_DAMPING, err)
            d.qpos[:7] = np.clip(d.qpos[:7] + dq, m.jnt_range[:7, 0], m.jnt_range[:7, 1])
        mujoco.mj_forward(m, d)
        self._target_pos = d.site_xpos[self._tcp].copy()
        self._target_yaw = yaw
        self.controller.command(d, self._target_pos, rot)
        mujoco.mj_forward(m, d)
        self._tare = d.sensordata[:6].copy()  # bias the F/T sensor in free space, as on a real cell
