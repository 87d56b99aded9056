"""`hil actor`: one actor process of a block, talking to the learner over zenoh only.

`build_actor` composes the loop with its hooks (DESIGN §5 order, see `hil.actors.hooks`):
operator link, reset side, classifier, recorder, keeper meter and learner link.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch

from hil.actors.authority import AuthorityGate
from hil.actors.build import make_components
from hil.actors.delivery import LearnerLink
from hil.actors.hooks import Events
from hil.actors.loop import ActorLoop, NextFeatures
from hil.actors.metering import MeterLink
from hil.actors.recording import Recorder
from hil.actors.reset_side import ResetSide
from hil.actors.rewarding import ClassifierHook
from hil.actors.supervision import OperatorLink
from hil.cell.protocol import cell_of
from hil.config import HilConfig
from hil.events import HumanCharge
from hil.inbox import HaltListener
from hil.keys import Keys
from hil.proc import process_main
from hil.transport import Bus, Transport, bus_refusals, open_transport

__all__ = ["run_actor", "build_actor", "main", "add_arguments"]


def build_actor(cfg: HilConfig, actor_id: str, out: Path, seed: int, transport: Transport) -> ActorLoop:
    """The actor of a block: its loop with every hook the config asks for."""
    from hil.rewards.frames import CAMERAS
    from hil.rewards.runtime import ClassifierReward, reward_version

    env, safety, base, slot = make_components(cfg)
    keys = Keys(cfg.transport.block)
    cell = cell_of(env)
    if cfg.operator.mode != "none" and cell is None:
        raise ValueError("operators supervise the insertion cell only (operator.mode must be 'none')")
    if cfg.reward.classifier and set(CAMERAS) - set(cfg.cell.cameras.names):
        raise ValueError("reward.classifier needs cell.cameras.names = [\"front\", \"wrist\"]")
    halt = HaltListener(transport, keys, slot.rejections)
    loop = ActorLoop(actor_id, env, cfg.actor, safety, base, slot, seed=seed, reward_version=reward_version(cfg),
                     halt=halt.halted)
    events = Events(actor_id, transport, keys)
    period = 1.0 / cfg.cell.control_hz
    link = LearnerLink(actor_id, transport, keys, cfg.actor.batch_transitions, cfg.actor.resend_after_s,
                       cfg.actor.max_lead_steps, slot.rejections, lambda: status(loop),
                       hold_episodes=cell is not None, flow_control=cfg.actor.mode != "nominal",
                       reward_version=loop.reward_version, halted=loop.halt_requested)
    transport.subscribe(keys.checkpoints, slot.inbox)
    hooks = [NextFeatures(loop), link,
             Recorder(actor_id, out / "episodes", events, cfg.actor.record_frames_every, loop.reward_version)]
    if cfg.operator.mode != "none":
        gate = AuthorityGate(actor_id, cfg.operator)
        transport.subscribe(keys.operator(actor_id), gate.inbox)
        hooks.append(OperatorLink(actor_id, gate, cfg.operator, transport, keys, events, cell, period,
                                  halted=loop.halt_requested, service=link.service))
    if cell is not None:
        hooks.append(ResetSide(actor_id, cfg, env, cell, events, transport, keys, seed))
    if cfg.reward.classifier:
        hooks.append(ClassifierHook(ClassifierReward(cfg.reward.classifier, cfg.reward, actor_id),
                                    cfg.cell.reward.success, events))
    if cfg.block.keeper:
        hooks.append(MeterLink(actor_id, transport, keys, period, cfg.operator.mode != "none",
                               halted=loop.halt_requested, rejections=slot.rejections))
    loop.attach(hooks)
    loop.events = events
    return loop


def status(loop: ActorLoop) -> dict:
    """The actor's counters: the loop's, then each hook's."""
    out = loop.counters()
    for hook in loop.hooks.hooks:
        if hasattr(hook, "counters"):
            out.update(hook.counters())
    return out


def run_actor(cfg: HilConfig, actor_id: str, out: Path, steps: int, seed: int, bus: Bus | None = None,
              transport: Transport | None = None, drain_timeout_s: float = 60.0, stop=None) -> dict:
    """Run episodes until `steps` transitions were sent (or a halt), drain, write status.json."""
    torch.set_num_threads(cfg.actor.torch_threads)
    transport = transport or open_transport(cfg.transport, bus, principal=f"actor:{actor_id}")
    loop = build_actor(cfg, actor_id, out, seed, transport)
    if stop is not None:  # a signal finishes the current step, closes the record, then leaves
        stop.on_stop = lambda: setattr(loop, "halted", True)
    try:
        # A restarted actor goes on after its last record (records are never overwritten; the
        # learner de-duplicates by (actor, episode, step), so new numbers are new data).
        episode = max((int(f.stem.split("-")[1]) for f in (Path(out) / "episodes").glob("ep-*.mcap")), default=0)
        first = episode + 1
        while loop.stats.steps < steps and not loop.halted and not (stop is not None and stop()):
            episode += 1
            loop.run_episode(episode, seed + episode - 1 if episode == first else None, max_steps=steps)
        link = loop.hooks.find(LearnerLink)
        drained = link.drain(drain_timeout_s)
        resets = loop.hooks.find(ResetSide)
        result = {**status(loop), "drained": drained, "halted": loop.halted,
                  "episode_success": loop.stats.episode_success, "interventions": loop.stats.interventions,
                  "human_charges": _charges_by_role(loop.events.log),
                  **(resets.status() if resets else {}),
                  "swaps": [{"version": v, "latency_s": lat} for v, lat in loop.slot.swaps],
                  "bus_refused": bus_refusals(transport)}
        out.mkdir(parents=True, exist_ok=True)
        (out / "status.json").write_text(json.dumps(result, indent=2))
        link.beat()  # one last heartbeat with the final counters
        return result
    finally:
        loop.env.close()
        transport.close()


def _charges_by_role(log_records: list) -> dict[str, float]:
    out: dict[str, float] = {}
    for rec in log_records:
        if isinstance(rec, HumanCharge):
            out[rec.role] = out.get(rec.role, 0.0) + rec.seconds
    return out


def add_arguments(p) -> None:
    p.add_argument("--id", required=True, help="actor id, e.g. a0 (used in keys and file names)")
    p.add_argument("--out", type=Path, required=True, help="folder for episodes/*.mcap and status.json")
    p.add_argument("--steps", type=int, required=True, help="transitions to send before stopping")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode")


def _run(cfg: HilConfig, args, stop) -> int:
    status = run_actor(cfg, args.id, args.out, args.steps, args.seed, stop=stop)
    return 0 if status["drained"] else 3


def main(argv: list[str] | None = None) -> int:
    return process_main("hil actor", "Run one actor of a block (episodes → MCAP + zenoh).", add_arguments, _run,
                        argv, log_name=lambda a: f"actor {a.id}")


if __name__ == "__main__":
    sys.exit(main())
