"""`hil block run CONFIG --out DIR`: a block as a pipeline of stages (`hil.app.stages`).

Output: DIR/card.toml + card.sha256 (frozen), DIR/eval/baseline/, DIR/config.toml (frozen)
and config.sha256, DIR/demos/ (when the block records its own), DIR/logs/,
DIR/actors/<id>/episodes/*.mcap + status.json, DIR/learner/, DIR/keeper/,
DIR/eval/candidate/, DIR/eval-stages/, DIR/shadow/, DIR/arms/<arm>/ + DIR/eval/<arm>/ (the
card's cheaper arms), DIR/summary.json, DIR/report/.
"""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

from hil.app import arms, regression, stages
from hil.app.processes import BlockError
from hil.config import load_config

__all__ = ["BlockError", "run_block", "STAGES"]

# The block, in order. A new stage is one entry here.
STAGES = (
    stages.freeze_card,  # prepare
    stages.check_inputs,  # refuse a bad classifier or actor count before the baseline's evaluation
    stages.evaluate_baseline,  # the NO_RL exit when the baseline meets the KPI
    stages.diagnose_chunks,  # an ACT baseline: the NO_RL exit on stale chunks or action semantics
    stages.check_feasibility,  # the NO_RL exit when even a perfect candidate cannot pay
    stages.admit_classifier,
    stages.record_demos,
    stages.freeze_config,
    arms.start_independent_arms,  # the arms whose data exist already, in workers beside training
    regression.start_baseline_batches,  # Stage B's baseline batches, in the same workers after them
    stages.train,  # processes, supervision, halt
    regression.stop_baseline_batches,  # those not started: dropped (Stage B runs what it needs)
    arms.start_arms,  # the rest of the card's arms (RL-dependent), in workers beside the next four
    stages.select_candidate,  # evaluate
    stages.evaluate_candidate,
    regression.regression,  # Stage B
    stages.shadow,  # Stage C
    arms.finish_arms,  # (the attribution table)
    stages.summarise,  # report (the card's hash is checked after every stage: `run_block`)
    stages.report,
    stages.visualise,
)


def configured_card(name: str) -> Path:
    """The card a config names (`block.card`): the default card for "", a relative path from the
    working directory or else from the repository root; ConfigError when neither holds it."""
    from hil.budgets.card import DEFAULT_CARD
    from hil.config import ConfigError

    if not name:
        return DEFAULT_CARD
    path = Path(name)
    for candidate in (path, DEFAULT_CARD.parent.parent.parent / path):
        if candidate.is_file():
            return candidate
    raise ConfigError(f"block.card: no card file {name!r} (looked in the working directory and the repository)")


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def run_block(config: Path | None, out: Path, overrides: list[str] | None = None, echo=print,
              card_path: Path | None = None, viz: str | None = None, resume: bool = False) -> dict:
    """Run every stage of a block; returns the summary with the verdict and the report's path.
    With `resume`, `out` is a stopped block: it goes on from training (`stages.resume`)."""
    if resume:
        state = stages.resume(Path(out), echo, viz)
        todo = STAGES[STAGES.index(stages.train):]
    else:
        cfg = load_config(config, overrides or [])
        state = stages.BlockState(cfg, Path(out), card_path or configured_card(cfg.block.card), echo, viz,
                                  overridden=tuple(item.split("=", 1)[0].strip() for item in overrides or ()))
        todo = STAGES
    timings = {}
    stage = todo[0]
    # SIGTERM as Ctrl-C in every stage (training installs its own handlers, then restores these):
    # the arms' workers are stopped and the line names the stage.
    old_term = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        for stage in todo:
            t0 = time.monotonic()
            state = stage(state)
            timings[stage.__name__] = round(time.monotonic() - t0, 1)
            if state.finished:
                break
            if state.card_file_sha:  # an edited card stops the block at the next stage, not at the report
                stages.check_card_unchanged(state)
    except KeyboardInterrupt:
        raise BlockError(f"interrupted (Ctrl-C or SIGTERM) in stage {stage.__name__}: every worker stopped, "
                         f"the records so far are kept in {state.out}") from None
    finally:
        signal.signal(signal.SIGTERM, old_term)
        if state.arms_in_flight is not None:  # a stage failed while arms ran: stop them
            state.arms_in_flight.abort()
        if state.eval_worker is not None:
            state.eval_worker.close()
    name = "stage_timings-resumed.json" if resume else "stage_timings.json"
    (state.out / name).write_text(json.dumps(timings, indent=1))
    echo("stages (s): " + ", ".join(f"{k} {v:.0f}" for k, v in timings.items() if v >= 1.0))
    return state.result()
