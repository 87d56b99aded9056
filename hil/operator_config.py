"""The config sections of the people around a block: the scripted supervisor's model
(`[operator.supervisor]`) and the operator process (`[operator]`: its mode, window, credential).
Re-exported by `hil.config`, the one place configs are loaded from.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from hil.configio import ConfigError

__all__ = ["SupervisorConfig", "OperatorConfig"]


@dataclass(frozen=True)
class SupervisorConfig:
    """The scripted supervisor. preset "person" (the default) models a person at the cell
    (`hil.operator.person`); preset "oracle" is the first wave's supervisor, kept for
    comparison: it watches the true fixture frame and corrects with the nominal skill.
    Step counts are control steps (0.1 s at 10 Hz)."""

    preset: str = "person"  # "person" | "oracle"
    near_contact_m: float = 0.004  # peg tip this close above the fixture top counts as "near contact"
    misalign_m: float = 0.003  # gross lateral error near contact: beyond the chamfer
    force_spike_n: float = 35.0  # wrist force that triggers a takeover (a safety trigger: no patience)
    stall_steps: int = 10  # no depth progress for this many steps near contact is a stall (person: 40)
    stall_progress_m: float = 0.0005
    handback_depth_m: float = 0.004  # oracle: hand back once the peg is this deep in the hole
    max_takeover_steps: int = 35  # hand back anyway after this long
    max_takeovers_per_episode: int = 1
    # -- the person --
    reaction_steps_mean: float = 3.0  # noticing → first command: lognormal, mean 0.3 s (human simple RT)
    reaction_steps_sd: float = 1.0
    attention: float = 0.85  # chance that a non-safety event is noticed while it lasts, per episode
    perception_sd_m: float = 0.001  # a person sees the hole to about a millimetre (per takeover)
    # A part turned against the hole by more than this, pressed on the fixture, is worth a
    # correction (a 20 mm peg in a 1 mm clearance enters up to about 0.05 rad); the person sees
    # the turn to about perception_sd_rad (per takeover) and turns the part while pressing.
    askew_rad: float = 0.04
    perception_sd_rad: float = 0.01
    contact_force_n: float = 2.0  # the peg is pressing on the fixture (a person waits for contact)
    # The policy explores this long in the phases where it can act (α > 0) before any
    # correction but a safety one: 1 s of an 8 s episode (HIL-SERL waits 20–30 steps of longer ones).
    patience_steps: int = 10
    person_stall_steps: int = 20  # the skill's spiral search gets this long before a stall counts
    engage_depth_m: float = 0.001  # hand back once the peg is this far into the chamfer
    correction_steps: int = 10  # a correction is short: hand back after this many steps anyway
    correction_gain: float = 0.6  # of the perceived lateral error closed per step
    trust_window: int = 10  # episodes over which the person judges the policy's recent success
    trust_success: float = 0.9  # recent success at which corrections stop (safety ones stay)
    min_willingness: float = 0.0
    fatigue_per_hour: float = 0.25  # reaction time grows, attention falls by this fraction per shift hour
    rest_every_min: float = 50.0  # a supervisor rests rest_min after this long on shift (charged)
    rest_min: float = 10.0
    # When the first command is due, look again and let be an event that has passed (a spike
    # already eased, a peg already aligned, a stall already moving): in the 5 k bench blocks 50
    # of 93 spike takeovers began after the force had fallen below half the threshold.
    recheck_before_acting: bool = False

    def __post_init__(self) -> None:
        if self.preset not in ("person", "oracle"):
            raise ConfigError(f"operator.supervisor.preset must be 'person' or 'oracle', got {self.preset!r}")
        checks = {"reaction_steps_mean": self.reaction_steps_mean >= 0, "reaction_steps_sd": self.reaction_steps_sd >= 0,
                  "attention": 0.0 <= self.attention <= 1.0, "perception_sd_m": self.perception_sd_m >= 0,
                  "patience_steps": self.patience_steps >= 0, "correction_steps": self.correction_steps >= 1,
                  "trust_window": self.trust_window >= 1, "trust_success": 0.0 < self.trust_success <= 1.0,
                  "min_willingness": 0.0 <= self.min_willingness <= 1.0, "fatigue_per_hour": self.fatigue_per_hour >= 0,
                  "rest_every_min": self.rest_every_min > 0, "rest_min": self.rest_min >= 0,
                  "correction_gain": 0.0 < self.correction_gain <= 1.0, "engage_depth_m": self.engage_depth_m >= 0,
                  "askew_rad": self.askew_rad > 0, "perception_sd_rad": self.perception_sd_rad >= 0,
                  "contact_force_n": self.contact_force_n >= 0}
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise ConfigError("operator.supervisor: out of range: " + ", ".join(f"{k} = {getattr(self, k)}" for k in bad))


@dataclass(frozen=True)
class OperatorConfig:
    """Who may take over an actor, and how the actor listens."""

    mode: str = "none"  # "none" | "scripted" | "teleop" | "stub" (teleop driven by `script`)
    # The person at this operator holds the safety operator's credential (hil.signing): only then
    # are its E-stop clears accepted on a signed block. Anyone may press the E-stop.
    safety_credential: bool = False
    script: str = ""  # JSON-lines event script for mode "stub"
    # lockstep: the actor waits for the operator's reply to each state (simulation speed), for
    # scripted supervisors and stub scripts. A person's window (mode "teleop") always runs the
    # cell at its control rate on the wall clock, whatever this says (`in_lockstep`).
    lockstep: bool = True
    # Who sits at this operator's window, by the name the card's owners use. When it is the
    # card's safety owner (owners.safety), the launcher hands this operator the safety
    # operator's credential: the person can clear an E-stop from the window.
    person: str = ""
    safety_owner: str = ""  # the card's safety owner, set by the launcher (the window says who clears an E-stop)
    reply_timeout_s: float = 2.0  # lockstep: give up waiting for a reply after this long
    deadline_s: float = 0.25  # operator messages older than this (wall clock) are stale
    # An operator holding authority that sends no fresh command leaves the cell in a safe hold
    # (zero motion, nobody's action: kept out of replay); after this many such steps the
    # takeover ends ("operator silent") and the policy acts again.
    silent_hold_steps: int = 10
    teleop_speed: float = 0.5  # normalized action per held key
    window: bool = True  # teleop: show the pygame window (SDL's dummy driver when headless)
    window_size: tuple[int, int] = (1000, 600)  # the teleop window, px (width, height)
    view_px: int = 224  # the supervisor's camera images (square, ≤ 256); 0 = the window asks for none
    takeover_overhead_s: float = 3.0  # human cell time per takeover beyond its duration
    label_s: float = 2.0  # human cell time per success/failure label
    estop_clear_s: float = 30.0  # human cell time to inspect and clear an E-stop
    estop_wait_s: float = 60.0  # an actor waits this long (wall) for an E-stop clear, then halts
    supervisor: SupervisorConfig = field(default_factory=SupervisorConfig)

    @property
    def in_lockstep(self) -> bool:
        """The actor waits for a reply to each state: never with a person at the window."""
        return self.lockstep and self.mode != "teleop"

    @property
    def person_at_window(self) -> bool:
        """A person supervises (teleop, or the stub that stands in for one): a takeover lasts
        until they hand back, across an episode's end."""
        return self.mode in ("teleop", "stub")

    def __post_init__(self) -> None:
        if not 0 <= self.view_px <= 256:
            raise ConfigError(f"operator.view_px must be within 0..256 (the cell's offscreen buffer), got {self.view_px}")
        if len(self.window_size) != 2 or self.window_size[0] < 480 or self.window_size[1] < 320:
            raise ConfigError(f"operator.window_size must be [width, height] of at least [480, 320], got "
                              f"{list(self.window_size)}")
