"""The insertion cell's config sections (`[cell]` and its tables), part of `hil.config`'s schema."""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["ControllerConfig", "ActionConfig", "CameraConfig", "RewardWeights", "SafetyConfig", "EvaluatorConfig",
           "SkillConfig", "CellConfig"]


@dataclass(frozen=True)
class ControllerConfig:
    """Cartesian impedance gains (the seed's gain-adaptation parameters)."""

    stiffness_pos: float = 3000.0  # N/m, per axis
    damping_pos: float = 120.0  # N·s/m
    stiffness_rot: float = 80.0  # N·m/rad
    damping_rot: float = 4.0  # N·m·s/rad
    nullspace_stiffness: float = 1.0  # N·m/rad towards the home posture
    # Anti-windup: the target stays within this of the TCP, so a peg pressed on the fixture top
    # or jammed meets at most ~24 N from the spring when it slips (8 mm × 3000 N/m). 15 mm (45 N)
    # doubled the skill's protective stops on tight-offset and the learned residual's (NOTES.md).
    max_target_lag_m: float = 0.008


@dataclass(frozen=True)
class ActionConfig:
    """Scale of the normalized [-1, 1] action (x, y, z, yaw) per 10 Hz step."""

    scale_pos_m: float = 0.01
    scale_yaw_rad: float = 0.05


@dataclass(frozen=True)
class CameraConfig:
    names: tuple[str, ...] = ()  # any of "front", "wrist"; empty = no images
    width: int = 64
    height: int = 64


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the separately logged reward terms."""

    pose_progress: float = 10.0  # per metre of approach to the hole mouth
    depth_progress: float = 40.0  # per metre of insertion
    success: float = 5.0
    # The knee sits above the skill's own 15 N push: a 5 N knee (with weight 0.1, then 1.0)
    # either barely counted the 60 N spikes that end episodes in protective stops, or taught
    # the residual not to push at all (success 0.00). Measured in NOTES.md (third session).
    force: float = 1.0  # per unit of the force penalty φ(F) = max(0, F − force_free_n) / force_free_n
    force_free_n: float = 20.0  # wrist force (N) below which the force penalty is zero
    jerk: float = 0.05
    outside: float = 1.0
    protective_stop: float = 0.0  # once, on the step a protective stop ends the episode


@dataclass(frozen=True)
class SafetyConfig:
    """Limits of the projection Π_C, which lives outside every policy."""

    workspace_lo: tuple[float, float, float] = (0.35, -0.2, 0.0)  # TCP box, m
    workspace_hi: tuple[float, float, float] = (0.75, 0.2, 0.30)
    max_rate: float = 0.6  # max |a_t - a_{t-1}| per component, normalized units
    joint_margin_rad: float = 0.05
    force_limit_n: float = 60.0  # wrist force that raises a protective stop
    deadline_s: float = 0.05  # actions older than this are rejected
    force_free_n: float = 5.0  # wrist force (N) below which the arm counts as free (reset evidence)


@dataclass(frozen=True)
class EvaluatorConfig:
    """Physical success, judged from simulator state only."""

    success_depth_m: float = 0.018  # peg tip this far below the fixture top
    yaw_tolerance_rad: float = 0.05
    lateral_slack_m: float = 0.0005  # beyond half the clearance


@dataclass(frozen=True)
class SkillConfig:
    """The nominal skill (hil/cell/skill.py): the demo source, the residual base and the
    scripted supervisor's correction. Distances in m, per-step amounts per control step."""

    hover_m: float = 0.015  # above the fixture top while aligning
    contact_m: float = 0.002  # where the slow insert phase starts
    approach_tol_m: float = 0.002
    align_tol_m: float = 0.0003
    yaw_tol_rad: float = 0.01
    settle_speed: float = 0.01  # m/s below which the TCP counts as settled
    gain: float = 0.8  # fraction of the remaining error commanded per step
    insert_speed_m: float = 0.003  # per step, downwards
    descend_speed_m: float = 0.006
    push_force_n: float = 15.0  # insert pushes down only while the wrist force is below this
    # Spiral search when the insert stalls on the fixture top (the peg landed beside the hole):
    search: bool = True
    search_stall_force_n: float = 9.0  # pressing at least this hard ...
    search_stall_steps: int = 3  # ... this many steps, still above the drop depth, starts it
    search_drop_m: float = 0.0005  # below the fixture top by this much: in the chamfer, search over
    search_pitch_m: float = 0.0015  # spiral pitch: under the 2.9 mm capture width (chamfer + clearance)
    search_step_m: float = 0.0005  # arc length per step; faster sweeps skip over the chamfer
    search_force_n: float = 5.0  # press lightly while sliding (friction)
    search_radius_m: float = 0.004  # restart from the estimate beyond this (3σ of the large calibration error)
    # In contact (insert, search) command no yaw: hold the yaw aligned before contact, so that a
    # turn made by a person or a residual stays instead of being squared back to the gripper's
    # estimate (the part-tolerance experiment: a turned part must be turned in, against the
    # gripper's frame). Off by default: the default card's baseline is unchanged.
    insert_holds_yaw: bool = False


@dataclass(frozen=True)
class CellConfig:
    control_hz: float = 10.0
    physics_dt: float = 0.002
    max_episode_steps: int = 80
    slice: str = "nominal"
    sampling: str = "nominal"  # "nominal", "stress" (held-out ranges) or "stress:<factor>" (one of them)
    manifest: str = ""  # path to a randomization manifest; "" = the packaged default
    calibration_epoch_episodes: int = 10
    hardware_force_limit_n: float = 150.0  # the arm's own reflex, beyond Π_C
    # Instability fallback: gains other than `controller` (a tuned schedule) fall back to it at
    # once when the wrist force swings by more than this with alternating sign (0 = off).
    gain_guard_swing_n: float = 25.0
    # Initial-state bin: TCP start relative to the true hole mouth (m, rad).
    start_offset_xy: float = 0.03  # uniform half-range in x and y
    start_height: tuple[float, float] = (0.05, 0.08)  # above the fixture top
    start_yaw: float = 0.15  # uniform half-range of TCP yaw
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    action: ActionConfig = field(default_factory=ActionConfig)
    skill: SkillConfig = field(default_factory=SkillConfig)
    cameras: CameraConfig = field(default_factory=CameraConfig)
    reward: RewardWeights = field(default_factory=RewardWeights)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    evaluator: EvaluatorConfig = field(default_factory=EvaluatorConfig)
