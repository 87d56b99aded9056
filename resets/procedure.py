"""Reset procedures in simulation: who does what, how long it takes, what evidence closes it.

`run_reset` takes the FSM from a reset state to idle (evidence passed) or to its
failure action, models the people involved (durations drawn from `ResetConfig`, in
cell time), and returns the ledger row and the human-time charges.
"""

from __future__ import annotations

import numpy as np

from hil.cell.layout import TCP_IN_FIXTURE
from hil.cell.protocol import Cell
from hil.config import CellConfig, ResetConfig
from hil.events import HumanCharge, ResetRecord
from hil.resets.fsm import RESET_TABLE, ResetFSM

__all__ = ["ResetRecord", "run_reset", "initial_state_in_bin"]


def initial_state_in_bin(cell: Cell, cfg: CellConfig) -> bool:
    """The task card's initial-state bin: TCP start relative to the true hole mouth."""
    dx, dy, dz, _ = (float(v) for v in cell.true_state()[TCP_IN_FIXTURE])
    slack = 0.003  # the arm settles a few mm from its commanded start
    lo, hi = cfg.start_height
    return (abs(dx) <= cfg.start_offset_xy + slack and abs(dy) <= cfg.start_offset_xy + slack
            and lo - slack <= dz <= hi + slack and abs(cell.tcp_yaw()) <= cfg.start_yaw + 0.05)


def run_reset(fsm: ResetFSM, cfg: ResetConfig, cell_cfg: CellConfig, rng: np.random.Generator, reason: str,
              check_evidence) -> tuple[ResetRecord, list[HumanCharge]]:
    """Run the procedure of `fsm.state`. `check_evidence()` → (ok, detail) is called once the
    owner's allowed actions are done (e.g. it resets the cell and checks the initial bin)."""
    state = fsm.state
    spec = RESET_TABLE[state]
    manual, replaced, shift, human = False, 0, False, 0.0
    if state == "task_reset":
        fsm.check("retract")
        fsm.check("replace_object")
        duration = cfg.auto_reset_s
        if rng.random() < cfg.manual_reset_prob:
            manual = True
            human = float(rng.uniform(*cfg.manual_reset_s))
            duration += human
            shift = bool(rng.random() < cfg.initial_shift_prob)
    elif state == "jam":
        fsm.check("validated_retreat")  # no policy action: the validated retreat only
        manual = True
        human = float(rng.uniform(*cfg.jam_inspect_s))
        duration = human
        replaced = int(rng.random() < cfg.jam_replace_prob)
    elif state == "protective_stop":
        fsm.check("documented_recovery")
        manual = True
        human = float(rng.uniform(*cfg.pstop_recovery_s))
        duration = human
    elif state == "camera_fault":
        fsm.check("bounded_probe")
        duration = cfg.probe_s
    else:  # reward_ambiguity: no robot motion; the evaluator owner adjudicates
        human = float(rng.uniform(*cfg.adjudication_s))
        duration = human
    ok, detail = check_evidence()
    outcome = fsm.complete(ok, detail)
    if not ok:
        human += cfg.review_s  # manual review / inspection / incident workflow
        duration += cfg.review_s
        fsm.release_hold(f"{outcome} done")
    role = "labeling" if state == "reward_ambiguity" else "reset"
    charges = [HumanCharge(fsm.actor, fsm.episode, role, human, f"reset:{state}", fsm.cell_time_s)] if human else []
    record = ResetRecord(fsm.actor, fsm.episode, state, spec.owner, reason, duration, outcome, ok, manual, replaced,
                         state == "camera_fault", shift, human)
    return record, charges
