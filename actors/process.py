"""`hil actor`: one actor process of a block, talking to the learner over zenoh only."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import torch

from hil.actors.authority import AuthorityGate
from hil.actors.build import CELL_ID, make_components
from hil.actors.metering import MeterLink
from hil.actors.reset_side import ResetSide
from hil.rewards.frames import CAMERAS
from hil.rewards.runtime import ClassifierReward, reward_version
from hil.actors.loop import ActorLoop
from hil.config import HilConfig
from hil.proc import add_config_arguments, load_config_or_none, settle_gc, stop_on_signals
from hil.keys import Keys
from hil.transport import Bus, Transport, open_transport

__all__ = ["run_actor", "main", "add_arguments"]


def run_actor(cfg: HilConfig, actor_id: str, out: Path, steps: int, seed: int, bus: Bus | None = None,
              transport: Transport | None = None, drain_timeout_s: float = 60.0) -> dict:
    """Run episodes until `steps` transitions were sent (or a halt), drain, write status.json."""
    torch.set_num_threads(cfg.actor.torch_threads)
    env, safety, base, slot = make_components(cfg)
    transport = transport or open_transport(cfg.transport, bus)
    gate = None
    if cfg.operator.mode != "none":
        if cfg.actor.env_id != CELL_ID:
            raise ValueError("operators supervise the insertion cell only (operator.mode must be 'none')")
        gate = AuthorityGate(actor_id, cfg.operator)
    reward_model = None
    if cfg.reward.classifier:
        if set(CAMERAS) - set(cfg.cell.cameras.names):
            raise ValueError("reward.classifier needs cell.cameras.names = [\"front\", \"wrist\"]")
        reward_model = ClassifierReward(cfg.reward.classifier, cfg.reward, actor_id)
    keys = Keys(cfg.transport.block)
    cell = env.unwrapped
    resets = ResetSide(actor_id, cfg, env, cell, transport, keys, seed) if hasattr(cell, "true_state") else None
    meter = (MeterLink(actor_id, transport, keys, 1.0 / cfg.cell.control_hz, cfg.operator.mode != "none")
             if cfg.block.keeper else None)
    loop = ActorLoop(actor_id, env, cfg.actor, safety, base, slot, out / "episodes", transport,
                     keys, cfg.learner, deterministic=False, seed=seed, gate=gate,
                     operator_cfg=cfg.operator, reward_model=reward_model, reward_version=reward_version(cfg),
                     success_weight=cfg.cell.reward.success, resets=resets, meter=meter)
    if bus is None:  # a process of its own: its signals and its GC are ours
        # A signal finishes the current step, closes the record, then leaves.
        stop_on_signals(on_stop=lambda: setattr(loop, "halted", True))
        settle_gc()
    try:
        episode = 0
        while loop.stats.steps < steps and not loop.halted:
            episode += 1
            loop.run_episode(episode, seed if episode == 1 else None, max_steps=steps)
        drained = loop.drain(drain_timeout_s)
        status = {**loop.counters(), "drained": drained, "halted": loop.halted,
                  "episode_success": loop.stats.episode_success, "interventions": loop.stats.interventions,
                  "human_charges": _charges_by_role(loop.authority_log + (resets.charges if resets else [])),
                  **(resets.status() if resets else {}),
                  "swaps": [{"version": v, "latency_s": lat} for v, lat in slot.swaps]}
        out.mkdir(parents=True, exist_ok=True)
        (out / "status.json").write_text(json.dumps(status, indent=2))
        loop._service()  # one last heartbeat with the final counters
        return status
    finally:
        env.close()
        transport.close()


def _charges_by_role(log_records: list) -> dict[str, float]:
    from hil.events import HumanCharge

    out: dict[str, float] = {}
    for rec in log_records:
        if isinstance(rec, HumanCharge):
            out[rec.role] = out.get(rec.role, 0.0) + rec.seconds
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p)
    p.add_argument("--id", required=True, help="actor id, e.g. a0 (used in keys and file names)")
    p.add_argument("--out", type=Path, required=True, help="folder for episodes/*.mcap and status.json")
    p.add_argument("--steps", type=int, required=True, help="transitions to send before stopping")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="hil actor", description="Run one actor of a block (episodes → MCAP + zenoh).")
    add_arguments(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format=f"[actor {args.id}] %(message)s")
    cfg = load_config_or_none("hil actor", args.config, args.overrides)
    if cfg is None:
        return 2
    status = run_actor(cfg, args.id, args.out, args.steps, args.seed)
    return 0 if status["drained"] else 3


if __name__ == "__main__":
    sys.exit(main())
