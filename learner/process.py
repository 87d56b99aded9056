"""`hil learner`: the learner process of a block."""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

from hil.config import HilConfig
from hil.inbox import HaltListener
from hil.keys import Keys
from hil.learner.demos import demo_files, load_demo_transitions, sparse_demo_labels
from hil.learner.service import LearnerService
from hil.policy import policy_dims
from hil.proc import process_main
from hil.transport import Bus, Transport, bus_refusals, open_transport
from hil.vision import image_features_of, vision_dims

__all__ = ["run_learner", "main"]


def run_learner(cfg: HilConfig, out: Path, bus: Bus | None = None, transport: Transport | None = None,
                stop=None) -> dict:
    """Serve until the launcher's halt (or `stop()`: a signal in a process of its own);
    returns the final counters. A keeper halt stops the updates (and writes a checkpoint),
    but the learner keeps persisting what the actors still send."""
    obs_dim, act_dim = policy_dims(cfg.actor.mode, cfg.actor.env_id, cfg.actor.episode_clock, cfg.actor.env_kwargs)
    features, layout = image_features_of(cfg), None  # the encoder runs here only over the demos' frames
    if features is not None:
        obs_dim, head = vision_dims(cfg, features)
        layout = (head, features.view_dim, features.n_views, features.encoder.sha256)
    demos = None
    if cfg.block.demos:
        horizon = cfg.cell.max_episode_steps if cfg.actor.episode_clock else 0
        from hil.actors.build import demo_base_actions  # MuJoCo's skill and the cell's layout: only with demos

        labels = sparse_demo_labels(cfg, "learner")  # a sparse block: the classifier relabels the demos
        demos = load_demo_transitions(demo_files(cfg.block.demos), cfg.actor.mode, cfg.actor.residual_alpha,
                                      clock_horizon=horizon, base_actions=demo_base_actions(cfg), vision=features,
                                      labels=labels)
        if labels is not None:
            logging.getLogger("hil.learner").info(
                "sparse reward: the classifier labeled %d of %d demos a success", int(demos["reward"].sum()),
                len(set(demos["episode"].tolist())))
    transport = transport or open_transport(cfg.transport, bus, principal="learner")
    try:
        service = LearnerService(cfg, out, transport, obs_dim, act_dim, demos, vision=layout)
        halts = HaltListener(transport, Keys(cfg.transport.block), service.rejections)

        def should_stop() -> bool:
            done = False
            for h in halts.poll():
                if h.by == "keeper":
                    service.halt(h.reason)
                else:
                    done = True
            return done or (stop is not None and stop())

        counters = {**service.run(should_stop), "bus_refused": bus_refusals(transport)}
        (Path(out) / "status.json").write_text(json.dumps(counters, indent=2))
        return counters
    finally:
        transport.close()


def _add_arguments(p) -> None:
    p.add_argument("--out", type=Path, required=True, help="folder for checkpoints/, replay/ and status.json")


def _run(cfg: HilConfig, args, stop) -> int:
    run_learner(cfg, args.out, stop=stop)
    return 0


def main(argv: list[str] | None = None) -> int:
    return process_main("hil learner", "Run the learner of a block (RLPD over zenoh).", _add_arguments, _run, argv,
                        log_name=lambda a: "learner")


if __name__ == "__main__":
    sys.exit(main())
