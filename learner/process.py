"""`hil learner`: the learner process of a block."""

from __future__ import annotations

import argparse
import json
import logging
import queue
import sys
from pathlib import Path

from hil.config import HilConfig
from hil.proc import add_config_arguments, load_config_or_none, settle_gc, stop_on_signals
from hil.policy import policy_dims
from hil.keys import Keys
from hil.learner.demos import demo_files, load_demo_transitions
from hil.learner.service import LearnerService
from hil.codec import CodecError
from hil.messages import Halt
from hil.transport import Bus, Transport, open_transport

__all__ = ["run_learner", "main"]


def run_learner(cfg: HilConfig, out: Path, bus: Bus | None = None, transport: Transport | None = None,
                stop=None) -> dict:
    """Serve until a halt message (or SIGTERM/SIGINT, or `stop()`); returns final counters."""
    obs_dim, act_dim = policy_dims(cfg.actor.mode, cfg.actor.env_id, cfg.actor.episode_clock)
    demos = None
    if cfg.block.demos:
        horizon = cfg.cell.max_episode_steps if cfg.actor.episode_clock else 0
        demos = load_demo_transitions(demo_files(cfg.block.demos), cfg.actor.mode, cfg.actor.residual_alpha,
                                      clock_horizon=horizon)
    transport = transport or open_transport(cfg.transport, bus)
    try:
        service = LearnerService(cfg, out, transport, obs_dim, act_dim, demos)
        halt: queue.Queue = queue.Queue()
        transport.subscribe(Keys(cfg.transport.block).halt, halt)
        signalled = lambda: False  # noqa: E731
        if bus is None:  # a process of its own: its signals and its GC are ours
            signalled = stop_on_signals()
            settle_gc()
        def should_stop() -> bool:
            # A keeper halt stops the updates (and writes a checkpoint) but the learner keeps
            # persisting what the actors still send; the launcher's halt ends it.
            while not halt.empty():
                try:
                    h = Halt.from_bytes(halt.get_nowait()[1])
                except CodecError:
                    return True
                if h.by == "keeper":
                    service.halt(h.reason)
                else:
                    return True
            return signalled() or (stop is not None and stop())

        counters = service.run(should_stop)
        (Path(out) / "status.json").write_text(json.dumps(counters, indent=2))
        return counters
    finally:
        transport.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="hil learner", description="Run the learner of a block (RLPD over zenoh).")
    add_config_arguments(p)
    p.add_argument("--out", type=Path, required=True, help="folder for checkpoints/, replay/ and status.json")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="[learner] %(message)s")
    cfg = load_config_or_none("hil learner", args.config, args.overrides)
    if cfg is None:
        return 2
    run_learner(cfg, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
