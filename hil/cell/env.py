"""The insertion cell as a Gymnasium env (`hil/InsertionCell-v0`).

Action: (4,) in [-1, 1], a 10 Hz end-effector delta (x, y, z, yaw) scaled by
`ActionConfig` to metres and radians. It moves the impedance target, which is kept
within `max_target_lag_m` of the TCP (anti-windup); roll and pitch stay square to
the table. Physics: 2 ms steps, 50 per control step, run by MuJoCo in C.

Observation: a dict with "state" (float32, layout `STATE_LAYOUT`) and one
(H, W, 3) uint8 image per configured camera ("front", "wrist"). The fixture pose
in the state is the calibrated estimate; the true pose stays in the simulator.

`info` holds "is_success" (the evaluator's verdict) and "record", a frozen
`CellStepInfo` with the reward terms, the verdict and the episode's parameters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import gymnasium as gym
import mujoco
import numpy as np

from hil.cell.controller import CartesianImpedance, rotation_error
from hil.cell.layout import FORCE, STATE_DIM, STATE_LAYOUT, TCP_IN_FIXTURE, state_slice
from hil.cell.protocol import SafetyContext
from hil.cell.model import PANDA_Q_HOME, CellGeometry, build_mjcf, fixture_wall_layout
from hil.cell.adapt import CellAdaptation
from hil.cell.perturb import CellPerturbations
from hil.cell.placement import COMPILED_CLEARANCE, CellPlacement, peg_down
from hil.cell.randomization import SAMPLINGS, CellParams, load_manifest
from hil.cell.views import CellViews
from hil.cell.reward_terms import RewardInput, RewardTerms, compute_reward_terms
from hil.config import CellConfig
from hil.evaluator import EvaluatorInput, Verdict, judge, wrap_square_yaw

__all__ = ["InsertionCellEnv", "CellStepInfo", "SafetyContext", "STATE_LAYOUT", "STATE_DIM", "state_slice", "R_DOWN"]

R_DOWN = np.diag([1.0, -1.0, -1.0])
_PART_STREAM = 0x9A27  # the part draw's stream key beside the episode seed: other draws never shift


@dataclass(frozen=True)
class CellStepInfo:
    """Typed per-step record of the cell (goes into MCAP later)."""

    step: int
    reward_terms: RewardTerms
    verdict: Verdict
    force_n: float  # |wrist force|, N
    protective_stop: bool
    stop_reason: str
    params: CellParams
    gain_fallback: str = ""  # set on the step whose instability restored the approved gains


class InsertionCellEnv(CellPlacement, CellViews, CellAdaptation, CellPerturbations, gym.Env):
    """The cell; besides Gymnasium's API it implements `hil.cell.protocol.Cell`."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, config: CellConfig | None = None, render_mode: str | None = None, **overrides) -> None:
        cfg = config or CellConfig()
        if overrides:  # gym.make("hil/InsertionCell-v0", slice="tight-offset")
            cfg = replace(cfg, **overrides)
        self.cfg = cfg
        self.render_mode = render_mode
        self.geometry = CellGeometry()
        self.manifest = load_manifest(cfg.manifest or None)
        self.manifest.slice(cfg.slice)  # fail early on an unknown slice
        if cfg.sampling not in SAMPLINGS:
            raise ValueError(f"sampling must be one of {', '.join(SAMPLINGS)}, got {cfg.sampling!r}")
        n_sub = round(1.0 / cfg.control_hz / cfg.physics_dt)
        if n_sub < 1:
            raise ValueError("control period must be at least one physics step")
        self.n_substeps = int(n_sub)
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(self.geometry, clearance=COMPILED_CLEARANCE, timestep=cfg.physics_dt))
        self.data = mujoco.MjData(self.model)
        self.controller = CartesianImpedance(self.model)
        self.controller.set_gains(cfg.controller, PANDA_Q_HOME)
        m = self.model
        self._tcp = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tcp")
        self._peg_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "peg")
        self._peg_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "peg")
        self._peg_geom_pos0 = m.geom_pos[self._peg_geom].copy()  # the part exactly in the gripper
        self._peg_geom_quat0 = m.geom_quat[self._peg_geom].copy()
        self._part_rng: np.random.Generator | None = None
        self._part_askew = False  # this episode's part sits off the gripper's frame (CellParams.part_offset)
        # The compiler marks the peg's frame as its body's (an optimization that ignores a later
        # geom_pos/geom_quat): an askew part needs its own.
        m.geom_sameframe[self._peg_geom] = 0
        # The collision midphase culls with the peg body's bounding box from compile time (the
        # body holds one node: the peg): a turned part reaches outside it, and its contacts with
        # the walls would be culled. An askew part gets a box around it, the square one the
        # compiled box (hil.cell.env._apply_params).
        self._peg_bvh = int(m.body_bvhadr[self._peg_body])
        assert m.body_bvhnum[self._peg_body] == 1, "the peg body's only collision geom is the peg"
        self._peg_bvh0 = m.bvh_aabb[self._peg_bvh].copy()
        self._fixture_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "fixture")
        self._walls = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)
                       for n, *_ in fixture_wall_layout(self.geometry, COMPILED_CLEARANCE)]
        # The same culling holds for the fixture: its boxes are the compiled walls', and a
        # tighter hole moves the walls inwards, out of them. Each reset widens every box by
        # the walls' shift (hil.cell.env._apply_params).
        a, n = int(m.body_bvhadr[self._fixture_body]), int(m.body_bvhnum[self._fixture_body])
        self._fixture_bvh = slice(a, a + n)
        self._fixture_bvh0 = m.bvh_aabb[self._fixture_bvh].copy()
        # The peg body carries the flange (fixed mass) and the peg (randomized mass).
        self._peg_body_mass = float(m.body_mass[self._peg_body])
        self._peg_inertia_nominal = m.body_inertia[self._peg_body].copy()
        self._flange_mass = self._peg_body_mass - self.manifest.params["mass"].nominal
        self._cam_pos0 = m.cam_pos.copy()  # nominal views: perturbations are offsets from these
        self._light0 = m.light_diffuse.copy()
        self._renderer: mujoco.Renderer | None = None  # observation cameras
        self._view_renderer: mujoco.Renderer | None = None  # render() for people
        self._people_renderers: dict[int, mujoco.Renderer] = {}  # render_views() by size: the supervisor, the live view
        self._optics: dict[str, tuple[int, float]] = {}  # camera → (id, tan(fovy / 2)), for view_marks
        self._safety = cfg.safety

        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)
        spaces = {"state": gym.spaces.Box(-np.inf, np.inf, shape=(STATE_DIM,), dtype=np.float32)}
        for cam in cfg.cameras.names:
            if cam not in ("front", "wrist"):
                raise ValueError(f"unknown camera {cam!r}; the cell has 'front' and 'wrist'")
            spaces[cam] = gym.spaces.Box(0, 255, shape=(cfg.cameras.height, cfg.cameras.width, 3), dtype=np.uint8)
        self.observation_space = gym.spaces.Dict(spaces)

        self._episode_index = 0
        self._calibration_epoch = -1
        self._calibration_error = (0.0, 0.0, 0.0)
        self.params: CellParams | None = None
        self._vel = np.zeros(6)
        self._state = np.zeros(STATE_DIM, dtype=np.float64)
        self._pstop, self._stop_reason = False, ""
        self._estimate = (0.0, 0.0, 1.0, 0.0, 0.0)  # x, y, cos yaw, sin yaw, yaw: set by every reset
        self._correction = (0.0, 0.0, 0.0)  # a measured calibration error, subtracted from every estimate
        self._gains = cfg.controller  # what the impedance law runs now (the approved gains at reset)
        self._tuned = False  # _gains differ from the approved ones: the guard watches (kept, not compared per step)
        self._gain_fallback = ""
        self._force_hist = (0.0, 0.0)  # |F| one and two steps ago: the instability guard's input
        self._noise: np.random.Generator | None = None  # sensor noise of the observation-noise stress factor

    # -- reset ---------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:  # a seeded reset starts a fresh calibration history
            self._episode_index = 0
            self._calibration_epoch = -1
        epoch = self._episode_index // max(1, self.cfg.calibration_epoch_episodes)
        if epoch != self._calibration_epoch:
            self._calibration_epoch = epoch
            self._calibration_error = self.manifest.sample_calibration_error(self.cfg.slice, self.np_random)
        self.params = self.manifest.sample(
            self.np_random, self.cfg.slice, self.cfg.sampling, self.geometry.fixture_xy, self._calibration_error
        )
        if seed is not None or self._part_rng is None:  # the parts' own stream, seeded with the episode
            self._part_rng = np.random.default_rng(None if seed is None else [seed, _PART_STREAM])
        part = self.manifest.sample_part(self._part_rng, self.cfg.slice, self.cfg.sampling)
        if any(part):
            self.params = replace(self.params, part_offset=part)
        self._episode_index += 1
        # Sensor noise (held-out stress only) has its own stream, so other draws stay as they were.
        self._noise = (np.random.default_rng(int(self.np_random.integers(2**62)))
                       if any(self.params.observation_noise) else None)
        self._apply_params(self.params)
        self._place_arm()
        self._steps = 0
        self._pstop = False
        self._stop_reason = ""
        self._restore_gains("")
        self._gain_fallback = ""
        self._force_hist = (0.0, 0.0)
        self._actions = (np.zeros(4), np.zeros(4), np.zeros(4))
        self._frames: dict[str, np.ndarray] = {}
        obs = self._observe(capture=True)
        self._reward_in = self._reward_input()
        verdict = self._judge()
        return obs, {"is_success": verdict.success, "verdict": verdict, "params": self.params}

    # -- step ----------------------------------------------------------------------------------
    def step(self, action):
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (4,) or not np.isfinite(a).all():
            raise ValueError(f"action must be 4 finite numbers, got {action!r} (Π_C should have rejected it)")
        a = np.minimum(np.maximum(a, -1.0), 1.0)  # ufuncs: np.clip costs 3× more on (4,)
        cfg = self.cfg
        if self._pstop:
            a = np.zeros(4)  # a latched protective stop holds the arm; the episode is over
        tcp = self.data.site_xpos[self._tcp]
        lag = cfg.controller.max_target_lag_m
        self._target_pos = np.minimum(np.maximum(self._target_pos + a[:3] * cfg.action.scale_pos_m, tcp - lag), tcp + lag)
        tcp_yaw = self._yaw()
        yaw = self._target_yaw + float(a[3]) * cfg.action.scale_yaw_rad
        self._target_yaw = min(max(yaw, tcp_yaw - 0.2), tcp_yaw + 0.2)
        self._run_physics(peg_down(self._target_yaw))
        self._steps += 1
        self._actions = (a, self._actions[0], self._actions[1])

        obs = self._observe(capture=False)
        fx, fy, fz = self._state[FORCE]
        force = math.sqrt(fx * fx + fy * fy + fz * fz)
        if force > cfg.hardware_force_limit_n and not self._pstop:
            self.protective_stop(f"arm reflex: wrist force {force:.0f} N > {cfg.hardware_force_limit_n:.0f} N")
        fallback = self._guard_gains(force)
        reward_in = self._reward_input(force)
        terms = compute_reward_terms(self._reward_in, reward_in, cfg.reward)
        self._reward_in = reward_in
        verdict = self._judge()
        terminated = verdict.success or self._pstop
        truncated = not terminated and self._steps >= cfg.max_episode_steps
        record = CellStepInfo(self._steps, terms, verdict, force, self._pstop, self._stop_reason, self.params,  # type: ignore[arg-type]
                              fallback)
        return obs, terms.total, terminated, truncated, {"is_success": verdict.success, "record": record}

    def _run_physics(self, target_rot: np.ndarray) -> None:
        """Advance one control period: old command until the actuator delay, then the new one.

        With cameras on, frames are captured `camera_latency` before the period ends.
        """
        m, d = self.model, self.data
        marks = self._marks
        done = 0
        commanded = False
        for mark in marks:
            if mark > done:
                mujoco.mj_step(m, d, nstep=mark - done)
                done = mark
            if not commanded and done >= self._delay_sub:
                self.controller.command(d, self._target_pos, target_rot)
                commanded = True
            if self.cfg.cameras.names and done == self._capture_sub:
                self._capture()

    def protective_stop(self, reason: str) -> None:
        """Latch a protective stop (called by Π_C or the arm reflex); ends the episode."""
        if not self._pstop:
            self._pstop = True
            self._stop_reason = reason
            self._target_pos = self.data.site_xpos[self._tcp].copy()

    # -- observation, reward input, evaluator -----------------------------------------------------
    def _yaw(self) -> float:
        r = self.data.site_xmat[self._tcp]
        return math.atan2(r[3], r[0])

    def _observe(self, capture: bool) -> dict[str, np.ndarray]:
        m, d, s = self.model, self.data, self._state
        s[0:3] = d.site_xpos[self._tcp]
        rotation_error(d.site_xmat[self._tcp].reshape(3, 3), R_DOWN, out=s[3:6])
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_SITE, self._tcp, self._vel, 0)
        s[6:9] = self._vel[3:]
        s[9:12] = self._vel[:3]
        np.subtract(d.sensordata[:6], self._tare, out=s[12:18])
        ex, ey, c, sn, eyaw = self._estimate
        dx, dy = s[0] - ex, s[1] - ey
        s[TCP_IN_FIXTURE] = (c * dx + sn * dy, -sn * dx + c * dy, s[2] - self.geometry.hole_depth, wrap_square_yaw(self._yaw() - eyaw))
        obs = {"state": s.astype(np.float32)}
        if self._noise is not None:  # what the policy sees; the cell's own state (Π_C, reward) stays true
            pos_m, force_n, torque_nm = self.params.observation_noise
            sigma = np.zeros(s.size, np.float32)
            sigma[0:3], sigma[12:15], sigma[15:18] = pos_m, force_n, torque_nm
            obs["state"] += (self._noise.standard_normal(s.size) * sigma).astype(np.float32)
        if self.cfg.cameras.names:
            if capture:
                self._capture()
            obs.update(self._frames)
        return obs

    def _peg_tip(self) -> np.ndarray:
        """World position (3,) of the centre of the peg's bottom face: the TCP site unless the
        part sits off the gripper's frame."""
        if not self._part_askew:
            return self.data.site_xpos[self._tcp]
        rot = self.data.geom_xmat[self._peg_geom].reshape(3, 3)
        return self.data.geom_xpos[self._peg_geom] + rot[:, 2] * self.geometry.peg_length / 2

    def peg_yaw(self) -> float:
        """Yaw of the part itself (rad, world): the TCP's unless the part sits askew."""
        if not self._part_askew:
            return self._yaw()
        r = self.data.geom_xmat[self._peg_geom]
        return math.atan2(r[3], r[0])

    def _reward_input(self, force: float = 0.0) -> RewardInput:
        tcp = tuple(self._peg_tip().tolist())  # floats: cheaper than (3,) arrays here
        lo, hi = self._safety.workspace_lo, self._safety.workspace_hi
        outside = not (lo[0] <= tcp[0] <= hi[0] and lo[1] <= tcp[1] <= hi[1] and lo[2] <= tcp[2] <= hi[2])
        return RewardInput(
            tcp=tcp,
            hole_mouth=self._hole_mouth,
            footprint_half=self._footprint_half,
            success_depth=self.cfg.evaluator.success_depth_m,
            force_n=force,
            force_free_n=self.cfg.reward.force_free_n,
            actions=self._actions,
            outside=outside,
            protective_stop=self._pstop,
        )

    def _judge(self) -> Verdict:
        p = self.params
        tip = self._peg_tip()
        return judge(
            EvaluatorInput(
                peg_tip=(float(tip[0]), float(tip[1]), float(tip[2])),
                peg_yaw=self.peg_yaw(),
                hole_xy=(p.fixture_pose[0], p.fixture_pose[1]),  # type: ignore[union-attr]
                hole_top_z=self.geometry.hole_depth,
                hole_yaw=p.fixture_pose[2],  # type: ignore[union-attr]
                clearance=p.clearance,  # type: ignore[union-attr]
                protective_stop=self._pstop,
            ),
            self.cfg.evaluator,
        )

    # -- the Cell protocol: status (perturbations: hil.cell.perturb) -----------------------------
    @property
    def stopped(self) -> bool:
        return self._pstop

    @property
    def stop_reason(self) -> str:
        return self._stop_reason

    def tcp_yaw(self) -> float:
        return self._yaw()

    # -- for Π_C (calibration and gains: hil.cell.adapt; cameras and views: hil.cell.views) ------
    def safety_context(self) -> SafetyContext:
        return SafetyContext(
            tcp_pos=self.data.site_xpos[self._tcp].copy(),
            q=self.data.qpos[:7].copy(),
            jacobian=self.controller.jacobian.copy(),
            wrist_force_n=float(np.linalg.norm(self._state[FORCE])),
            scale_pos_m=self.cfg.action.scale_pos_m,
            scale_yaw_rad=self.cfg.action.scale_yaw_rad,
            period_s=1.0 / self.cfg.control_hz,
        )
