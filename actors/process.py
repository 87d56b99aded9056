"""`hil actor`: one actor process of a block, talking to the learner over zenoh only.

`build_actor` composes the loop with its hooks (in the control step's order, see `hil.actors.hooks`):
operator link, reset side, classifier, recorder, keeper meter and learner link.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import torch

from hil.actors.authority import AuthorityGate
from hil.actors.build import make_components
from hil.actors.delivery import EpisodeRelease, LearnerLink
from hil.actors.hooks import ActorHook, EpisodeEnd, Events
from hil.actors.liveview import LiveView
from hil.actors.loop import ActorLoop, NextFeatures
from hil.actors.metering import MeterLink, charge_batch_steps
from hil.actors.recording import Recorder
from hil.actors.reset_side import ResetSide
from hil.actors.rewarding import ClassifierHook
from hil.actors.supervision import OperatorLink
from hil.cell.protocol import cell_of, viewable_cell_of
from hil.config import HilConfig
from hil.events import HumanCharge
from hil.inbox import HaltListener
from hil.keys import Keys
from hil.proc import process_main, wait_for_start_gate
from hil.records import read_episode
from hil.transport import Bus, Transport, bus_refusals, open_transport
from hil.viewlog import ViewLog

__all__ = ["run_actor", "build_actor", "main", "add_arguments", "merge_counters", "episode_counts"]

# Counters that hold a position rather than a count: a restarted incarnation carries them on
# from its predecessor's value (see `run_actor`), so the newest value is the block's.
_POSITIONS = frozenset({"steps", "sent_batches", "metered_ticks", "checkpoint_version", "unacked_transitions"})


def build_actor(cfg: HilConfig, actor_id: str, out: Path, seed: int, transport: Transport) -> ActorLoop:
    """The actor of a block: its loop with every hook the config asks for."""
    from hil.rewards.frames import CAMERAS
    from hil.rewards.runtime import ClassifierReward, reward_version

    env, safety, base, slot = make_components(cfg)
    keys = Keys(cfg.transport.block)
    cell = cell_of(env)
    if cfg.operator.mode == "scripted" and cell is None:
        raise ValueError("the scripted supervisor watches the insertion cell's geometry; on a stock env a person "
                         "supervises (operator.mode = 'teleop' or 'stub')")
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
                       reward_version=loop.reward_version, halted=loop.halt_requested, spool=out / "outbox",
                       encoder=slot.encoder_sha256)
    transport.subscribe(keys.checkpoints, slot.inbox)
    hooks = [NextFeatures(loop), link, EpisodeRelease(link),
             Recorder(actor_id, out / "episodes", events, cfg.actor.record_frames_every, loop.reward_version)]
    if cfg.operator.mode != "none":
        gate = AuthorityGate(actor_id, cfg.operator)
        transport.subscribe(keys.operator(actor_id), gate.inbox)
        hooks.append(OperatorLink(actor_id, gate, cfg.operator, transport, keys, events, cell, period,
                                  halted=loop.halt_requested, service=link.service,
                                  residual_alpha=cfg.actor.residual_alpha if cfg.actor.mode == "residual" else (),
                                  viewable=viewable_cell_of(env),
                                  force_limit_n=cfg.cell.safety.force_limit_n if cell is not None else 0.0))
    if cell is not None:
        hooks.append(ResetSide(actor_id, cfg, env, cell, events, transport, keys, seed))
    if cfg.reward.classifier:
        hooks.append(ClassifierHook(ClassifierReward(cfg.reward.classifier, cfg.reward, actor_id),
                                    cfg.cell.reward.success, events, sparse=cfg.reward.sparse))
    if cfg.viz.live:
        view = ViewLog.live(cfg.viz.live, cfg.transport.block, f"actor {actor_id}")
        if view is not None:
            recorder = next(h for h in hooks if isinstance(h, Recorder))
            operator = next((h for h in hooks if isinstance(h, OperatorLink)), None)
            hooks.append(LiveView(actor_id, view, cfg.viz, recorder, events, viewable_cell_of(env), operator))
    if cfg.block.keeper:
        hooks.append(MeterLink(actor_id, transport, keys, period, cfg.operator.mode != "none",
                               halted=loop.halt_requested, rejections=slot.rejections,
                               batch_steps=charge_batch_steps(cfg.block.lease_max_steps)))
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


def merge_counters(prior: dict, now: dict) -> dict:
    """One actor's counters over its incarnations: counts add, lists join (in order), tables
    merge key by key, positions, flags and names take the newest value."""
    out = dict(prior)
    for k, v in now.items():
        p = prior.get(k)
        if k in _POSITIONS or p is None or isinstance(v, (bool, str)) or isinstance(p, bool):
            out[k] = v
        elif isinstance(v, dict) and isinstance(p, dict):
            out[k] = merge_counters(p, v)
        elif isinstance(v, list) and isinstance(p, list):
            out[k] = p + v
        elif isinstance(v, (int, float)) and isinstance(p, (int, float)):
            out[k] = p + v
        else:
            out[k] = v
    return out


def _write_json(path: Path, data: dict) -> None:
    """Write then rename: a SIGKILL leaves the old file or the new one, never half of one.
    (No fsync: this guards against a dead process, not a dead machine.)"""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, path)


class StatusSnapshot(ActorHook):
    """After every episode: status.json as it stands, so that a killed actor's successor can
    carry its counters on (`final` false until the actor ends normally)."""

    RANK = {"end": 95}  # after the learner link has sent the episode

    def __init__(self, path: Path, snapshot) -> None:
        self.path, self.snapshot = path, snapshot

    def end(self, end: EpisodeEnd) -> EpisodeEnd:
        _write_json(self.path, {**self.snapshot(), "final": False})
        return end


def _prior_status(out: Path) -> dict:
    """The previous incarnation's counters (its last snapshot or final status), {} on a first start."""
    try:
        prior = json.loads((Path(out) / "status.json").read_text())
    except (OSError, ValueError):
        return {}
    return prior if isinstance(prior, dict) else {}


def _carry_on(prior: dict, records: dict) -> dict:
    """The predecessor's counters to go on from, checked against its closed records: an
    episode recorded after its last status snapshot (a snapshot lost to a full disk or a kill)
    ran, was sent from the outbox's spool, and was charged; without this its steps would run
    again, past the actor's quota. `records` is `episode_counts` of the episodes folder."""
    prior = {k: v for k, v in prior.items() if k not in ("final", "records")}  # recounted at the end
    missed = records["quota_steps"] - int(prior.get("steps", 0))
    if missed > 0:  # every step is charged, E-stop and hold steps too; only these count to the quota
        prior["steps"] = records["quota_steps"]
        prior["metered_ticks"] = max(int(prior.get("metered_ticks", 0)), records["steps"])
        prior["unsnapshotted_steps"] = int(prior.get("unsnapshotted_steps", 0)) + missed
    return prior


def run_actor(cfg: HilConfig, actor_id: str, out: Path, steps: int, seed: int, bus: Bus | None = None,
              transport: Transport | None = None, drain_timeout_s: float = 60.0, stop=None,
              report_records: bool = False) -> dict:
    """Run episodes until the actor's `steps` transitions were sent (or a halt), drain, write
    status.json. A restarted actor (status.json and records already in `out`) goes on where its
    predecessor's last complete episode left off: its quota, episode numbers, batch numbers and
    meter ticks continue, and its counters add to the predecessor's."""
    torch.set_num_threads(cfg.actor.torch_threads)
    transport = transport or open_transport(cfg.transport, bus, principal=f"actor:{actor_id}")
    loop = build_actor(cfg, actor_id, out, seed, transport)
    prior = _carry_on(_prior_status(out), episode_counts(Path(out) / "episodes"))
    link = loop.hooks.find(LearnerLink)
    # A predecessor killed between holding its episode's batch and closing the episode's record:
    # that batch was never published; dropped (its number reused) unless the record is closed.
    last = max((Path(out) / "episodes").glob("ep-*.mcap"), default=None)
    unrecorded = last is not None and read_episode(last)[1] is None
    link.outbox.settle_held(lambda ep: unrecorded and last is not None and ep == int(last.stem.split("-")[1]))
    loop.stats.steps = int(prior.get("steps", 0))
    link.outbox.seq = max(link.outbox.seq, int(prior.get("sent_batches", 0)))
    link.status = lambda: merge_counters(prior, status(loop))  # heartbeats show the block's counts
    live = loop.hooks.find(LiveView)
    if live is not None:
        live.tick = int(prior.get("steps", 0))  # the `step` timeline goes on across incarnations
    meter = loop.hooks.find(MeterLink)
    if meter is not None:
        meter.tick = meter.metered = int(prior.get("metered_ticks", 0))
        meter.lease = meter.tick + 1  # one step, as for a first step: then the keeper's grants

    def snapshot() -> dict:
        resets = loop.hooks.find(ResetSide)
        now = {**status(loop), "incarnations": 1, "episode_success": loop.stats.episode_success,
               "interventions": loop.stats.interventions, "human_charges": _charges_by_role(loop.events.log),
               **(resets.status() if resets else {}),
               "swaps": [{"version": v, "latency_s": lat} for v, lat in loop.slot.swaps],
               "bus_refused": bus_refusals(transport)}
        return merge_counters(prior, now)

    loop.attach([*loop.hooks.hooks, StatusSnapshot(Path(out) / "status.json", snapshot)])
    if stop is not None:  # a signal finishes the current step, closes the record, then leaves
        stop.on_stop = lambda: setattr(loop, "halted", True)
    # Started by a launcher beside the learner, keeper and operators: built, now wait for them.
    wait_for_start_gate(cfg.block.startup_timeout_s, lambda: loop.halted or (stop is not None and stop()))
    try:
        # Records are never overwritten: episode numbers go on after the last file (a partial
        # one included); the learner de-duplicates by (actor, episode, step).
        episode = max((int(f.stem.split("-")[1]) for f in (Path(out) / "episodes").glob("ep-*.mcap")), default=0)
        first = episode + 1
        while loop.stats.steps < steps and not loop.halted and not (stop is not None and stop()):
            episode += 1
            loop.run_episode(episode, seed + episode - 1 if episode == first else None, max_steps=steps)
        # Told to stop (the launcher's SIGTERM, or its death): what the learner has not yet
        # persisted stays in the outbox's spool for the next run, so do not wait on a learner
        # that may be gone.
        drained = link.drain(1.0 if stop is not None and stop() else drain_timeout_s)
        result = {**snapshot(), "drained": drained, "halted": loop.halted, "final": True}
        if report_records:
            result["records"] = episode_counts(Path(out) / "episodes")
        _write_json(Path(out) / "status.json", result)
        for _ in range(3 if report_records else 1):  # the last heartbeat: the final counters
            link.beat(result)
            time.sleep(0.2 if report_records else 0.0)
        return result
    finally:
        if live is not None:
            live.view.close()  # the live view: flushed before the process leaves
        loop.env.close()
        transport.close()


def episode_counts(folder: Path) -> dict:
    """This actor's records: steps of closed episodes (and of those, the ones that count to the
    quota: not E-stop or hold), steps of files cut short, files, closed files."""
    counts = {"steps": 0, "quota_steps": 0, "partial_steps": 0, "episodes": 0, "closed": 0}
    for f in sorted(Path(folder).glob("ep-*.mcap")):
        rows, record = read_episode(f)
        counts["episodes"] += 1
        if record is None:
            counts["partial_steps"] += len(rows)
        else:
            counts["steps"] += len(rows)
            counts["quota_steps"] += sum(r.get("authority") not in ("estop", "hold") for r in rows)
            counts["closed"] += 1
    return counts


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
    argv = sys.argv[1:] if argv is None else argv
    if any(a == "--join" or a.startswith("--join=") for a in argv):
        from hil.actors.join import join_main

        return join_main(argv)
    return process_main("hil actor", "Run one actor of a block (episodes → MCAP + zenoh).", add_arguments, _run,
                        argv, log_name=lambda a: f"actor {a.id}")


if __name__ == "__main__":
    sys.exit(main())
