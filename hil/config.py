"""One config source: typed frozen dataclasses loaded from TOML, overridable, hashed.

Every component takes its own section (a frozen dataclass). `load_config` reads a
TOML file into the root `HilConfig`, applies `key.path=value` overrides from the
CLI, validates every key and type (unknown keys are errors, not silently dropped),
and `config_hash` gives a stable SHA-256 of the result. The cell's sections live in
`hil.cell_config`, the operator's and supervisor's in `hil.operator_config`, the TOML/typing
machinery in `hil.configio`; all are re-exported here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil import ENV_ID
from hil.cell_config import (ActionConfig, CameraConfig, CellConfig, ControllerConfig, EvaluatorConfig,
                             RewardWeights, SafetyConfig, SkillConfig)
from hil.configio import (ConfigError, apply_overrides, config_hash, from_dict, read_toml, to_dict,
                          to_toml)
from hil.operator_config import OperatorConfig, SupervisorConfig

__all__ = [
    "ConfigError",
    "ControllerConfig",
    "ActionConfig",
    "SkillConfig",
    "CameraConfig",
    "RewardWeights",
    "SafetyConfig",
    "EvaluatorConfig",
    "CellConfig",
    "TransportConfig",
    "ActorConfig",
    "LearnerConfig",
    "BlockConfig",
    "SupervisorConfig",
    "OperatorConfig",
    "VizConfig",
    "ChallengeLimits",
    "RewardConfig",
    "FaultRates",
    "ResetConfig",
    "HilConfig",
    "from_dict",
    "to_dict",
    "load_config",
    "read_toml",
    "apply_overrides",
    "config_hash",
    "to_toml",
    "DEFAULT_CONFIG_DIR",
]

DEFAULT_CONFIG_DIR = Path(__file__).parent / "configs"


ROSTER_PERIOD_GUARD_S = 2.0  # a few of the launcher's roster periods (hil.signing.ROSTER_PERIOD_S = 0.5)


@dataclass(frozen=True)
class TransportConfig:
    """zenoh session. Peer mode on loopback with explicit endpoints needs nothing else
    running; client mode against a zenoh router (`zenohd`) scales out by config alone."""

    mode: str = "peer"  # "peer" or "client"
    listen: tuple[str, ...] = ()  # e.g. ["tcp/127.0.0.1:7447"]; the launcher fills these per process
    connect: tuple[str, ...] = ()  # peers or the router to connect to
    multicast_scouting: bool = False
    shared_memory: bool = True
    block: str = "block"  # key prefix: hil/<block>/...
    max_message_bytes: int = 64 * 1024 * 1024  # decoders reject anything larger
    # zenoh's lowlatency unicast transport (no batching, no QoS): p99 ~4× lower in bench/transport.py,
    # but it does not fragment, so it needs shared memory (one host) for checkpoints over 64 KB.
    low_latency: bool = False
    # The block's signing keys (hil.signing): the launcher generates DIR/keys and sets this;
    # "" = unsigned (tests on an in-process bus, hand-started processes without a block).
    keyring: str = ""
    # This run of the block (hil.freshness): the launcher sets a fresh one on every start and
    # resume; "" = no launcher (no roster to wait for).
    run: str = ""
    # A launched process that hears no roster from its launcher for this long stops (s): the
    # launcher's heartbeat, for the processes no parent-death signal reaches (remote actors).
    launcher_lost_s: float = 60.0

    def __post_init__(self) -> None:
        if not self.launcher_lost_s > ROSTER_PERIOD_GUARD_S:
            raise ConfigError(f"transport.launcher_lost_s must be more than {ROSTER_PERIOD_GUARD_S} s (the launcher "
                              f"announces its roster every 0.5 s), got {self.launcher_lost_s}")


@dataclass(frozen=True)
class ActorConfig:
    env_id: str = ENV_ID
    # Keyword arguments of a stock env's `gym.make(env_id, **env_kwargs)`, e.g.
    # `[actor.env_kwargs]` / `image_obs = true`. The insertion cell takes its own from [cell].
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    # Success of an episode in a stock Gymnasium env (the card states it): an info key the env
    # sets ("is_success", "succeed", …) or "return" (the episode's return reaches success_return).
    success_from: str = "is_success"
    success_return: float = 0.0
    mode: str = "policy"  # "policy" | "residual" | "nominal" (no learning: the skill alone)
    # The base under a residual: "nominal" (the skill), "bc" or "act" (base_checkpoint). With
    # "act", mode "nominal" is the approved chunk policy acting alone (an ACT baseline).
    residual_base: str = "nominal"
    base_checkpoint: str = ""  # the policy file of residual_base = "bc" or "act"
    chunk_horizon: int = 0  # an ACT base's execution horizon (steps per re-plan); 0 = its checkpoint's
    # Convert an ACT base's actions from the semantics its demos were recorded with (action scales,
    # control rate: its manifest) into the cell's. Off: executed as the checkpoint emits them.
    chunk_rescale: bool = False
    # α(phase) bounds the residual per nominal-skill phase: approach, align, descend, insert.
    # Zero in approach/align: exploration there only spoils the skill's settling; the value
    # is in contact (descend/insert), where the wrench says where the hole is.
    residual_alpha: tuple[float, float, float, float] = (0.0, 0.0, 0.3, 0.5)
    batch_transitions: int = 25  # transitions per message
    random_steps: int = 0  # uniform-random proposals before the first checkpoint (policy mode)
    resend_after_s: float = 3.0  # re-send unacknowledged batches this long after sending
    torch_threads: int = 1
    max_lead_steps: int = 400  # flow control: steps an actor may run ahead of the learner's UTD
    record_frames_every: int = 1  # camera frames to MCAP every N steps when the cell has cameras (0 = never)
    # Append the episode clock t / cell.max_episode_steps (0..1) to the policy observation (cell
    # only): a deterministic policy that cancels the base action otherwise sits still to the end.
    episode_clock: bool = False

    def __post_init__(self) -> None:
        if self.env_kwargs and self.env_id == ENV_ID:
            raise ConfigError(f"actor.env_kwargs {sorted(self.env_kwargs)}: the insertion cell takes its settings "
                              "from [cell]; env_kwargs are for a stock env (actor.env_id)")
        if self.residual_base not in ("nominal", "bc", "act"):
            raise ConfigError(f"actor.residual_base must be nominal, bc or act, got {self.residual_base!r}")
        if self.chunk_horizon < 0:
            raise ConfigError(f"actor.chunk_horizon must be ≥ 1 (or 0: the checkpoint's own), got {self.chunk_horizon}")


@dataclass(frozen=True)
class LearnerConfig:
    """RLPD (SAC + critic ensemble with LayerNorm + symmetric demo/online sampling)."""

    batch_size: int = 128
    utd: int = 2  # critic updates per env transition received
    demo_ratio: float = 0.5  # fraction of each batch drawn from the demo buffer
    interventions_to_demo: bool = True  # HIL-SERL: intervention steps join the demo buffer too
    # Subtracted from the reward of the policy's step just before a takeover (RLIF, Luo et al.
    # 2023): a correction stops the episode's own consequence, so without it the policy never
    # pays for what made the person step in. 0 = off.
    intervention_penalty: float = 0.0
    gamma: float = 0.95
    n_step: int = 1  # reward summed along the episode over up to this many steps before bootstrapping
    lr: float = 3e-4
    tau: float = 0.005
    ensemble: int = 4
    subset: int = 2  # random-subset minimum over this many target critics
    hidden: tuple[int, ...] = (128, 128)
    layer_norm: bool = True
    init_temperature: float = 0.01  # small: entropy must not outweigh the shaped per-step reward
    init_log_std: float = -2.5  # initial exploration noise (std ≈ 0.08 before tanh: 0.4 mm at α = 0.5)
    policy_ema: float = 0.0  # > 0: publish an average of the actor's weights (rate per actor update)
    warmup_transitions: int = 200  # online transitions before updates start
    actor_warmup_updates: int = 0  # critic-only updates first: an untrained critic misleads the actor
    checkpoint_every_updates: int = 250
    checkpoint_every_s: float = 10.0
    torch_threads: int = 1
    compile: bool = False  # torch.compile (inductor) the losses; eager with one warning where it cannot
    # Keep the compiled losses only where their first forward-and-backward runs at least this
    # many times as fast as eager's (timed at the first update); 0 keeps them regardless.
    compile_min_speedup: float = 1.05
    # The critic's matrix products: "torch" (MKL), "openblas" (numpy's), or "auto": the faster of
    # the two, timed at the first update on this host (hil.learner.gemm; MKL is slow on AMD).
    gemm: str = "auto"
    replay_capacity: int = 200_000
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("batch_size", "utd", "n_step", "ensemble", "replay_capacity"):
            if getattr(self, name) < 1:
                raise ConfigError(f"learner.{name} must be at least 1, got {getattr(self, name)}")
        if not 1 <= self.subset <= self.ensemble:
            raise ConfigError(f"learner.subset must be within 1..ensemble ({self.ensemble}), got {self.subset}")
        if not self.compile_min_speedup >= 0.0:
            raise ConfigError(f"learner.compile_min_speedup must be ≥ 0, got {self.compile_min_speedup}")
        if self.gemm not in ("auto", "torch", "openblas"):
            raise ConfigError(f"learner.gemm must be auto, torch or openblas, got {self.gemm!r}")


@dataclass(frozen=True)
class BlockConfig:
    actors: int = 2
    total_env_steps: int = 3000  # the block ends when the actors have sent this many transitions
    demos: str = ""  # directory of demo MCAP files for the demo buffer ("" = none)
    demo_episodes: int = 0  # when > 0 and demos == "": record this many successful skill demos first
    baseline: str = ""  # approved baseline policy file (BC); "" = the nominal skill
    seed: int = 0
    eval_episodes: int = 20  # evaluator success of the candidate checkpoint, per actor slice
    select_checkpoints: int = 6  # the candidate is the best of this many streamed checkpoints (1 = the final one)
    select_episodes: int = 10  # validation episodes per checkpoint, on seeds disjoint from the evaluation's
    # How long the launcher waits for the learner, keeper and operators' first heartbeats. A
    # learner imports torch, probes the compiler and encodes its demos first: ~17 s alone on a
    # slow 2-core host, past 60 s with three other blocks on it (a learning benchmark's seeds).
    startup_timeout_s: float = 180.0
    keeper: bool = False  # actors wait for the budget keeper to meter each step (`hil block run` turns it on)
    # How far an actor may run ahead of its meters, far from every limit (hil.budgets.lease);
    # near a limit the lease shrinks to one step. 1 = wait for every step to be metered.
    lease_max_steps: int = 64
    # The experiment card this config's blocks run under ("" = budgets/cards/default.toml); a
    # relative path is taken from the working directory, else from the repository root.
    # `hil block run --card` overrides it.
    card: str = ""
    arm_workers: int = 1  # the card's cheaper arms, this many at once in worker processes (≤ the cores)
    # With arm_workers > 1: the arms whose data exist before training (every route but the
    # RL-dependent offline-replay) start with training, niced, on the cores the learner leaves
    # to the actors, instead of after it (hil.app.arms.start_independent_arms).
    arms_beside_training: bool = True
    # The block's evaluations (baseline, checkpoint selection, candidate, Stage B) split over
    # this many processes (capped at the host's cores; same episodes, seeds and files as one).
    eval_workers: int = 2
    # During training the learner runs on learner.torch_threads cores of its own and every other
    # block process on the rest (hil.proc.cpu_layout), when the host has a core left over.
    pin_learner: bool = True
    # A process that dies mid-block is started again in place, at most `restarts` times over the
    # block, after restart_backoff_s, doubling with each restart of the same process.
    restarts: int = 3
    restart_backoff_s: float = 1.0
    # Actors on other hosts (README "several machines"): the block waits for this many to join
    # with `hil actor --join ROUTER --credentials DIR/join/r<i>.json`, through the launcher's
    # zenoh router, which then also listens on router_listen. A joined actor silent for
    # remote_lost_s has left; the block goes on without it (as without one that never joins
    # within join_timeout_s).
    remote_actors: int = 0
    router_listen: str = "tcp/0.0.0.0:7447"
    join_timeout_s: float = 600.0
    remote_lost_s: float = 120.0

    def __post_init__(self) -> None:
        if self.eval_workers < 1:
            raise ConfigError(f"block.eval_workers must be ≥ 1, got {self.eval_workers}")
        if self.arm_workers < 1:
            raise ConfigError(f"block.arm_workers must be ≥ 1, got {self.arm_workers}")
        if not 0 <= self.seed <= 999:  # hil.seeds.MAX_BLOCK_SEED: each block seed owns its training and demo seeds
            raise ConfigError(f"block.seed must be within 0..999, got {self.seed}")
        if self.lease_max_steps < 1:
            raise ConfigError(f"block.lease_max_steps must be ≥ 1, got {self.lease_max_steps}")
        if self.restarts < 0 or self.restart_backoff_s < 0:
            raise ConfigError(f"block.restarts and block.restart_backoff_s must be ≥ 0, got {self.restarts} and "
                              f"{self.restart_backoff_s}")


@dataclass(frozen=True)
class VizConfig:
    """The live rerun view of a running block (`hil block run --viz live`); off while `live` is ""."""

    live: str = ""  # a rerun viewer's gRPC address, rerun+http://HOST:PORT/proxy
    camera_every: int = 10  # actors render the view cameras for it every N steps (0 = never)
    camera_px: int = 96  # their size (square px, ≤ 256); they go to the MCAP record too, so --viz shows them

    def __post_init__(self) -> None:
        if self.camera_every < 0 or not 16 <= self.camera_px <= 256:
            raise ConfigError(f"viz.camera_every must be ≥ 0 and viz.camera_px within 16..256, got "
                              f"{self.camera_every} and {self.camera_px}")


@dataclass(frozen=True)
class ChallengeLimits:
    """Largest false-positive rate allowed per challenge category, and the held-out TPR floor."""

    held_out: float = 0.02
    partial: float = 0.05
    near_miss: float = 0.05
    reset: float = 0.01
    camera_shift: float = 0.05
    lighting: float = 0.05
    occlusion: float = 0.05
    sensor_drift: float = 0.05
    # Every category with positives (held-out, moved cameras, light, occlusion, drifted sensors)
    # must reach this true-positive rate to be admitted.
    min_tpr: float = 0.6
    # With reward.sparse the classifier is the whole reward: a success it misses under a camera
    # shift, a light change or an occlusion is no reward at all. Every challenge category with
    # positives must then reach this higher rate (the block refuses the classifier otherwise).
    sparse_min_tpr: float = 0.8


@dataclass(frozen=True)
class RewardConfig:
    """Where reward comes from. With a classifier, its thresholded success
    replaces the success term of the shaped reward; the evaluator still judges success."""

    classifier: str = ""  # an admitted classifier file; "" = reward from the terms alone
    # HIL-SERL's reward: the classifier's success decision alone (1 or 0 a step), no shaped term
    # and nothing computed from the true hole pose. Needs `classifier`.
    sparse: bool = False
    target_fpr: float = 0.01  # threshold choice on held-out negatives (hil reward train)
    ambiguity_band: tuple[float, float] = (0.3, 0.7)  # a probability inside raises a reward-ambiguity event
    disagreement_window: int = 200  # steps in the rolling classifier/evaluator disagreement rate
    limits: ChallengeLimits = field(default_factory=ChallengeLimits)

    def __post_init__(self) -> None:
        if self.sparse and not self.classifier:
            raise ConfigError("reward.sparse = true is the classifier's success alone: set reward.classifier "
                              "to an admitted classifier file")


@dataclass(frozen=True)
class FaultRates:
    """Per-episode probability of each injected fault."""

    jam: float = 0.0  # the peg wedges 3 mm into the hole (the hole closes on it)
    force_spike: float = 0.0  # a 250 N push on the peg for one step → Π_C protective stop
    camera_freeze: float = 0.0  # frames go black (or freeze when no cameras: the state freezes)
    calibration_drift: float = 0.0  # the fixture estimate shifts 3 mm mid-episode
    reward_ambiguity: float = 0.0  # an ambiguous reward label for the episode


@dataclass(frozen=True)
class ResetConfig:
    """The reset procedures in simulation: modeled durations (cell time, s) and people."""

    faults: FaultRates = field(default_factory=FaultRates)
    schedule: tuple[str, ...] = ()  # "episode:fault" entries that always happen, e.g. ["3:jam"]
    auto_reset_s: float = 8.0  # an automatic task reset (retract, replace part)
    manual_reset_prob: float = 0.05  # a person has to replace / realign the part
    manual_reset_s: tuple[float, float] = (30.0, 90.0)  # uniform range
    initial_shift_prob: float = 0.2  # a manual reset moves the fixture (logged as an initial-state shift)
    jam_inspect_s: tuple[float, float] = (60.0, 180.0)
    jam_replace_prob: float = 0.3  # a jam damages the part: replaced
    pstop_recovery_s: tuple[float, float] = (45.0, 120.0)
    probe_s: float = 20.0  # a bounded calibration probe
    probe_fail_prob: float = 0.0  # the re-probe fails too: quarantine and hold
    adjudication_s: tuple[float, float] = (20.0, 60.0)  # the evaluator owner adjudicates an ambiguity
    adjudication_wall_s: float = 0.3  # wall time an actor holds for the adjudication (the learner is frozen)
    review_s: float = 120.0  # manual review after a failed completion check
    jam_force_n: float = 10.0  # jam detector: force above this ...
    jam_steps: int = 6  # ... with < 0.2 mm depth progress for this many steps, inside the hole
    probe_tolerance_m: float = 0.0015  # calibration probe: |estimate − true| beyond this fails


@dataclass(frozen=True)
class VisionConfig:
    """Image observations for the policy (the insertion cell's cameras through a frozen encoder).

    With an encoder the policy sees the robot's proprioception and wrench (18 floats, no fixture
    estimate) and every camera's encoder features; in residual mode the skill under it still reads
    its estimate. The actor sends `views` feature sets per step (view 0 unshifted, the others
    shifted by ±shift_px: DrQ); the learner picks one per sampled row."""

    encoder: str = ""  # a frozen encoder file (`hil vision pretrain`); "" = state observations
    encoder_sha256: str = ""  # when set, a file with another hash is refused before the block starts
    views: int = 5  # 1, 5 or 9
    shift_px: int = 4
    # Each camera's features through its own learned Linear → LayerNorm → tanh of this size, in the
    # actor and in every critic member, before the MLP (HIL-SERL's per-camera head); 0 = none.
    camera_head: int = 32

    @property
    def enabled(self) -> bool:
        return bool(self.encoder)

    def __post_init__(self) -> None:
        if self.views not in (1, 5, 9) or not 0 <= self.shift_px <= 16:
            raise ConfigError(f"vision.views must be 1, 5 or 9 and vision.shift_px within 0..16, got "
                              f"{self.views} and {self.shift_px}")
        if not 0 <= self.camera_head <= 1024:
            raise ConfigError(f"vision.camera_head must be within 0..1024 (0 = no learned head), got {self.camera_head}")


@dataclass(frozen=True)
class HilConfig:
    """Root of every config file."""

    cell: CellConfig = field(default_factory=CellConfig)
    transport: TransportConfig = field(default_factory=TransportConfig)
    actor: ActorConfig = field(default_factory=ActorConfig)
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    block: BlockConfig = field(default_factory=BlockConfig)
    operator: OperatorConfig = field(default_factory=OperatorConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    resets: ResetConfig = field(default_factory=ResetConfig)
    viz: VizConfig = field(default_factory=VizConfig)
    vision: VisionConfig = field(default_factory=VisionConfig)

    def __post_init__(self) -> None:
        if self.vision.enabled:
            if self.actor.env_id != ENV_ID:
                raise ConfigError(f"vision.encoder is for the insertion cell's cameras; env {self.actor.env_id!r} "
                                  "brings its own image observations (actor.env_kwargs)")
            cams = self.cell.cameras
            if not cams.names or cams.width != cams.height:
                raise ConfigError("vision.encoder needs square cameras: set cell.cameras.names = [\"front\", "
                                  f"\"wrist\"] (width = height), got {list(cams.names)} at {cams.width}×{cams.height}")
        sup = self.operator.supervisor
        if sup.patience_steps >= self.cell.max_episode_steps:
            raise ConfigError(f"operator.supervisor.patience_steps = {sup.patience_steps} is not shorter than an "
                              f"episode (cell.max_episode_steps = {self.cell.max_episode_steps})")


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> HilConfig:
    """Read a TOML config (or the defaults when path is None) and apply overrides."""
    data: dict[str, Any] = read_toml(path) if path is not None else {}
    data = apply_overrides(data, overrides or [])
    return from_dict(HilConfig, data)
