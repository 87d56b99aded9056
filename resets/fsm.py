"""The reset-owner state machine (README "Resets and faults" has its table of states and owners).

One per cell. The policy acts only in RUNNING (and only while no operator holds
authority and no E-stop is latched). Every reset state has one owner, a set of allowed
actions, the completion evidence that returns the cell to running, and the failure
action taken when that evidence fails. Every transition is a `ResetEvent` with its
owner and reason; every reset ends in its evidence or its failure action.
"""

from __future__ import annotations

from dataclasses import dataclass

from hil.events import ResetEvent

__all__ = ["ResetSpec", "RESET_TABLE", "RESET_STATES", "ResetEvent", "ResetFSM", "ResetViolation"]


@dataclass(frozen=True)
class ResetSpec:
    owner: str
    allowed: frozenset[str]  # actions that may move the robot in this state
    evidence: str  # what must be shown before running resumes
    failure_action: str  # what happens when the evidence fails


# The seed's table, row by row; "task_reset" is the normal task-failure reset (also used
# after a success: the part must be replaced either way).
RESET_TABLE: dict[str, ResetSpec] = {
    "task_reset": ResetSpec("reset_fsm", frozenset({"retract", "open_gripper", "replace_object"}),
                            "initial_state_in_card_bin", "safe_hold_manual_review"),
    "jam": ResetSpec("safety_owner", frozenset({"validated_retreat"}), "force_status_cleared", "stop_and_inspect"),
    "protective_stop": ResetSpec("vendor_procedure_owner", frozenset({"documented_recovery"}),
                                 "controller_status_ok", "incident_record"),
    "camera_fault": ResetSpec("calibration_owner", frozenset({"bounded_probe"}), "probe_and_epoch_pass",
                              "quarantine_episodes"),
    "reward_ambiguity": ResetSpec("evaluator_owner", frozenset(), "adjudication_recorded", "freeze_training"),
}
RESET_STATES = tuple(RESET_TABLE)
_OTHER_STATES = ("running", "safe_hold", "idle")


class ResetViolation(RuntimeError):
    """An action the current state does not allow (the caller must not move the robot)."""


class ResetFSM:
    """States: running, the five reset states, safe_hold, idle. Operator authority and the
    E-stop are overlays on running: `owner` is always exactly one name."""

    def __init__(self, actor: str = "") -> None:
        self.actor = actor
        self.state = "idle"
        self.operator_holds = False
        self.estop = False
        self.events: list[ResetEvent] = []
        self.violations = 0
        self.episode = 0
        self.cell_time_s = 0.0
        self.failure_actions: list[tuple[str, str]] = []  # (reset state, failure action taken)
        self._open_reset: str | None = None  # the reset state awaiting evidence or a failure action

    # -- who owns the robot ----------------------------------------------------------------------
    @property
    def owner(self) -> str:
        if self.estop:
            return "safety_operator"
        if self.state == "running":
            return "operator" if self.operator_holds else "policy"
        if self.state in RESET_TABLE:
            return RESET_TABLE[self.state].owner
        return "safety_owner" if self.state == "safe_hold" else "nobody"

    def policy_may_act(self) -> bool:
        return self.owner == "policy"

    def check(self, action: str) -> None:
        """Raise ResetViolation unless `action` is allowed now (counted)."""
        ok = (action == "policy" and self.policy_may_act()) or (
            action == "operator" and self.owner == "operator") or (
            self.state in RESET_TABLE and not self.estop and action in RESET_TABLE[self.state].allowed)
        if not ok:
            self.violations += 1
            raise ResetViolation(f"{action!r} is not allowed in {self.state} (owner {self.owner})")

    # -- transitions -----------------------------------------------------------------------------
    def _go(self, dst: str, reason: str) -> None:
        src, self.state = self.state, dst
        self.events.append(ResetEvent(self.actor, self.episode, src, dst, self.owner, reason, self.cell_time_s))

    def start_episode(self, episode: int) -> None:
        """From idle (or after a completed reset): the policy may act."""
        if self.state not in ("idle",):
            raise ResetViolation(f"cannot start an episode from {self.state}")
        self.episode = episode
        self._go("running", "episode start")

    def fault(self, state: str, reason: str) -> None:
        """A fault detected while running (or during a reset: the worse one takes over)."""
        if state not in RESET_TABLE or state == "task_reset":
            raise ValueError(f"unknown fault state {state!r}")
        if self.state in ("safe_hold",):
            return  # already held for review: the fault is recorded by the caller
        self.operator_holds = False  # a fault ends any takeover: its owner takes the robot
        if self._open_reset is not None and self._open_reset != state:
            # Interrupted before its evidence: the interrupted reset takes its failure action.
            self.failure_actions.append((self._open_reset, RESET_TABLE[self._open_reset].failure_action))
        self._open_reset = state
        self._go(state, reason)

    def end_episode(self, reason: str) -> None:
        if self.state == "running":
            self.operator_holds = False
            self._open_reset = "task_reset"
            self._go("task_reset", reason)

    def complete(self, evidence_ok: bool, detail: str = "") -> str:
        """Close the open reset: idle when the evidence passes, else its failure action.
        Returns the outcome ("completed" or the failure action)."""
        if self._open_reset is None or self.estop:
            raise ResetViolation(f"no reset to complete in {self.state}" + (" (E-stop latched)" if self.estop else ""))
        spec = RESET_TABLE[self._open_reset]
        if evidence_ok:
            outcome = "completed"
            self._go("idle", f"{spec.evidence}: {detail or 'pass'}")
        else:
            outcome = spec.failure_action
            self.failure_actions.append((self._open_reset, outcome))
            self._go("safe_hold", f"{spec.evidence} failed: {detail or 'fail'} → {outcome}")
        self._open_reset = None
        return outcome

    def release_hold(self, reason: str) -> None:
        """After manual review / inspection / incident workflow: back to idle."""
        if self.state == "safe_hold" and not self.estop:
            self._go("idle", reason)

    def set_operator(self, holds: bool) -> None:
        if holds and (self.state != "running" or self.estop):
            raise ResetViolation(f"no takeover in {self.state}" + (" under E-stop" if self.estop else ""))
        self.operator_holds = holds and self.state == "running"

    def set_estop(self, latched: bool) -> None:
        self.estop = latched
        if latched:
            self.operator_holds = False

    def drain_events(self) -> list[ResetEvent]:
        out, self.events = self.events, []
        return out
