"""What a block knows so far (`BlockState`), and the helpers its stages share.

The stages themselves: `hil.app.prepare` (before training) and `hil.app.stages` (training on).
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

from hil.config import HilConfig
from hil.seeds import seed_range

__all__ = ["BlockState", "VALIDATION_SEED0", "file_sha", "with_eval_worker", "watched", "not_the_cell"]

VALIDATION_SEED0 = seed_range("validation").start  # selection: disjoint from the evaluation seeds (hil.seeds)


@dataclass(frozen=True)
class BlockState:
    """What the block knows so far. Filled stage by stage; never mutated in place."""

    cfg: HilConfig
    out: Path
    card_path: Path
    echo: Callable[[str], None] = print
    viz: str | None = None
    overridden: tuple[str, ...] = ()  # config keys the user set with --set (a card may not replace them)
    card: object = None  # hil.budgets.card.ExperimentCard, frozen
    card_file_sha: str = ""  # SHA-256 of the card file's bytes at the freeze
    baseline: object = None  # hil.stats.SuccessRow on the failure slice
    baseline_eval_s: float = 0.0  # its evaluation's wall-clock (s): the yardstick of the stages after training
    frozen_config: Path | None = None
    halt_reason: str = ""
    wall_s: float = 0.0
    candidate_file: str = ""
    selection: tuple = ()  # ({"checkpoint", "validation_success"}, ...)
    candidate: object = None  # SuccessRow of the candidate on the evaluation seeds
    summary: dict | None = None
    report: dict | None = None
    report_path: Path | None = None
    finished: bool = False  # a stage ended the block (NO_RL before training)
    arms_in_flight: object = None  # hil.app.arms.ArmsInFlight between start_arms and finish_arms
    eval_worker: object = None  # hil.app.beside.EvalWorker: a share of each evaluation (until finish_arms)
    stage_b_ahead: object = None  # {(folder, episodes done): Future}: Stage B's baseline batches beside training

    def result(self) -> dict:
        """What `run_block` returns: the summary, the verdict and the report's path."""
        return {**(self.summary or {}), "verdict": self.report["verdict"], "report": str(self.report_path)}


def file_sha(path: Path) -> str:
    """SHA-256 of a file's bytes (hex)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def with_eval_worker(s: BlockState) -> BlockState:
    """The state with its evaluation worker started (`hil.app.beside`; none on one core or
    with block.eval_workers = 1)."""
    from hil.app.beside import EvalWorker

    return s if s.eval_worker is not None else replace(s, eval_worker=EvalWorker.start(s.cfg))


def watched(s: BlockState, name: str, policy: str) -> None:
    """The supervised evaluation beside the unassisted one: the seeded person watches the first
    evaluation seeds; its takeovers per episode enter ΔI (DIR/eval-supervised/<name>/)."""
    from hil import ENV_ID
    from hil.actors.evaluate import config_for_policy
    from hil.budgets.arms.watched import SUPERVISED_DIR, watched_evaluation

    if s.card.env_id != ENV_ID or s.card.arms.supervised_episodes <= 0:
        return  # the person model watches the insertion cell only
    t0 = time.monotonic()
    n = watched_evaluation(s.cfg, config_for_policy(s.cfg, policy), policy, s.card.failure_slice,
                           s.card.arms.supervised_episodes, s.out / SUPERVISED_DIR / name, seed=s.cfg.block.seed)
    s.echo(f"{name} watched by the person model: {n} takeovers in {s.card.arms.supervised_episodes} episodes "
           f"({time.monotonic() - t0:.0f} s)")


def not_the_cell(s: BlockState, what: str) -> bool:
    """True (and says so) when the block runs a stock Gymnasium env, where `what` does not apply."""
    from hil import ENV_ID

    if s.cfg.actor.env_id == ENV_ID:
        return False
    s.echo(f"{what}: not applicable to {s.cfg.actor.env_id} (the report says so)")
    return True
