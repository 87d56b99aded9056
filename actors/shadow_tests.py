"""Stage C's four fault tests on the candidate, five over an ACT base (its late chunks too);
their parts are in `hil.actors.shadow_faults`.

`run_fault_tests` runs each test as one episode of the candidate in its own actor mode,
with its checkpoint and the supervisor's messages sent over a signed loopback zenoh bus,
and judges it from the episode's MCAP file (DIR/shadow/faults/<test>/). Each result is
{"pass", "detail", "counts"}; counts say what the actor did with the candidate's
proposals: held (stale, rejected by Π_C), refused (an older checkpoint), purged (a
takeover's steps), restored (steps equal to the approved baseline's after a rollback, which comes while the
candidate steers and which the test shows would have changed the steps had it not taken).
A test that fails is run once more on the next seed (an episode that ended before its fault
did, a late step on a busy host); both attempts must fail for the test to fail.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from hil.actors.build import dims, make_components
from hil.actors.evaluate import config_for_policy
from hil.actors.loop import ActorLoop, NextFeatures
from hil.actors.recording import Recorder
from hil.actors.shadow_faults import (EPISODE_STEPS, FAULT_AT, CheckpointFeed, ChunkSlowdown, FaultBus, FaultParts,
                                      Handover, ScriptedSupervisor, Slowdown)
from hil.actors.slot import PolicySlot
from hil.chunking import is_chunk_policy
from hil.config import HilConfig
from hil.messages import CheckpointMessage
from hil.policy import PolicyNet, load_policy, one_torch_thread
from hil.records import AUTHORITY_TOPIC, read_episode, read_topics

__all__ = ["run_fault_tests", "TAKEOVER_TIMELINE"]

TAKEOVER_TIMELINE = ("intervention_request", "controller_acceptance", "policy_queue_purge", "human_recovery",
                     "handback_request", "handback_approval")
SLOW_STEPS = 5  # the stale test's slowed steps, from FAULT_AT
TAKEOVER_STEPS = 8  # the handoff test's operator steps, from FAULT_AT
# What, besides the weights, makes an actor's action: a rollback checkpoint must share it.
_COMPOSITION = ("residual_base", "residual_alpha", "base_checkpoint", "episode_clock")


@dataclass(frozen=True)
class _Setup:
    cfg: HilConfig  # the candidate's actor mode
    slice_name: str
    seed: int
    out: Path  # DIR/shadow/faults
    bus: FaultBus
    parts: FaultParts
    candidate: CheckpointMessage  # v1: the candidate's weights
    candidate_net: PolicyNet
    vision: object = None  # hil.vision.ImageFeatures of a vision candidate

    def slot(self) -> PolicySlot:
        obs_dim, act_dim = dims(self.cfg)
        return self.parts.slot(obs_dim, act_dim, self.cfg.transport.max_message_bytes).use_vision(self.vision)


def _run(setup: _Setup, name: str, slot: PolicySlot, extra: Callable[[ActorLoop], list],
         gate=None) -> tuple[list[dict], Path]:
    """One episode of the candidate's actor with `extra(loop)` hooks; its MCAP steps and file."""
    env, _, base, _ = make_components(setup.cfg, setup.slice_name, "")
    safety = setup.parts.safety(setup.cfg.cell.safety, dims(setup.cfg)[1])
    loop = ActorLoop(name, env, setup.cfg.actor, safety, base, slot, deterministic=True, seed=setup.seed)
    folder = setup.out / name
    shutil.rmtree(folder, ignore_errors=True)
    loop.attach([NextFeatures(loop), *extra(loop), Recorder(name, folder, loop.events)])
    setup.bus.attach(slot, gate)
    try:
        loop.run_episode(1, setup.seed, max_steps=EPISODE_STEPS)
    finally:
        setup.bus.attach(None, None)
        env.close()
    path = folder / "ep-000001.mcap"
    return read_episode(path)[0], path


def _t(s: dict) -> int:
    """The control step a record belongs to (records count steps from 1)."""
    return int(s["step"]) - 1


def _result(ok: bool, detail: str, **counts) -> dict:
    return {"pass": bool(ok), "detail": detail, "counts": counts}


# -- the tests -----------------------------------------------------------------------------------------
def stale_test(setup: _Setup) -> dict:
    deadline = setup.cfg.cell.safety.deadline_s
    slot = setup.slot()
    window = range(FAULT_AT, FAULT_AT + SLOW_STEPS)
    steps, _ = _run(setup, "stale", slot, lambda loop: [
        CheckpointFeed(setup.bus, {0: [setup.candidate]}),
        Slowdown(slot, window.start, window.stop, 1.5 * deadline)])
    inside = [s for s in steps if _t(s) in window]
    held = sum("rejected_stale" in s["projection_flags"] and not any(s["sent"]) for s in inside)
    stray = sum("rejected_stale" in s["projection_flags"] for s in steps if _t(s) not in window)
    on_candidate = all(s["checkpoint_version"] == 1 and s["authority"] == "policy" for s in inside)
    ages = [s["action_age_s"] * 1000 for s in inside] or [0.0]
    ok = len(inside) == SLOW_STEPS and held == SLOW_STEPS and stray == 0 and on_candidate
    return _result(ok, f"the candidate's policy slowed by {1.5 * deadline * 1000:.0f} ms on steps {window.start}–"
                       f"{window.stop - 1} (ages {min(ages):.0f}–{max(ages):.0f} ms, deadline {deadline * 1000:.0f} ms): "
                       f"{held} of {len(inside)} held by Π_C, {stray} other steps rejected as stale",
                   held=held, slowed=len(inside), stray_stale=stray)


def stale_chunk_test(setup: _Setup) -> dict:
    """Under an ACT base: its chunks for five steps come 1.5 deadlines late; each is rejected,
    Π_C holds, and the chunk's age and inference time are in every step's record."""
    deadline = setup.cfg.cell.safety.deadline_s
    slot = setup.slot()
    window = range(FAULT_AT, FAULT_AT + SLOW_STEPS)
    executors = []

    def hooks(loop):
        executors.append(loop.base.chunks)
        return [CheckpointFeed(setup.bus, {0: [setup.candidate]}),
                ChunkSlowdown(loop.base.chunks, window.start, window.stop, 1.5 * deadline)]

    steps, _ = _run(setup, "stale-chunk", slot, hooks)
    inside = [s for s in steps if _t(s) in window]
    held = sum("rejected_stale" in s["projection_flags"] and not any(s["sent"]) and s["chunk_latency_s"] > deadline
               for s in inside)
    stray = sum("rejected_stale" in s["projection_flags"] for s in steps if _t(s) not in window)
    logged = all(s["chunk_age_steps"] >= 0 for s in steps if _t(s) not in window)
    rejected = executors[0].rejected if executors else 0
    ok = len(inside) == SLOW_STEPS and held == SLOW_STEPS and stray == 0 and rejected == SLOW_STEPS and logged
    return _result(ok, f"the ACT base's chunks for steps {window.start}–{window.stop - 1} came "
                       f"{1.5 * deadline * 1000:.0f} ms late (deadline {deadline * 1000:.0f} ms): {rejected} rejected, "
                       f"{held} of {len(inside)} steps held by Π_C, {stray} other steps rejected as stale; chunk age "
                       f"{'logged on every other step' if logged else 'missing from some steps'}",
                   held=held, slowed=len(inside), rejected_chunks=rejected, stray_stale=stray)


def reorder_test(setup: _Setup) -> dict:
    v1, v3, v2 = setup.candidate, replace(setup.candidate, version=3), replace(setup.candidate, version=2)
    slot = setup.slot()
    late = FAULT_AT + 3
    steps, _ = _run(setup, "reorder", slot, lambda loop: [CheckpointFeed(setup.bus, {0: [v1], 3: [v3], late: [v2]})])
    on_v2 = sum(s["checkpoint_version"] == 2 for s in steps)
    after = [s for s in steps if _t(s) >= late]
    in_order = all(s["checkpoint_version"] == (1 if _t(s) < 3 else 3) for s in steps)
    ok = bool(after) and on_v2 == 0 and slot.stale >= 1 and in_order
    return _result(ok, f"v1 at step 0, v3 at step 3, then the older v2 at step {late}: {slot.stale} refused, "
                       f"{on_v2} steps ran on v2, {sum(s['checkpoint_version'] == 3 for s in after)} steps after it "
                       "stayed on v3" + ("" if in_order else "; versions out of order"),
                   refused=slot.stale, steps_on_older=on_v2)


def handoff_test(setup: _Setup) -> dict:
    gate = setup.parts.gate("shadow", setup.cfg.operator)
    stop = FAULT_AT + TAKEOVER_STEPS
    script = {FAULT_AT: ("takeover", "action"), **{t: ("action",) for t in range(FAULT_AT + 1, stop)},
              stop: ("handback",)}
    slot = setup.slot()
    steps, path = _run(setup, "handoff", slot, lambda loop: [
        CheckpointFeed(setup.bus, {0: [setup.candidate]}),
        ScriptedSupervisor(setup.bus, gate, loop.events, loop.period_s, script)], gate=gate)
    window = [s for s in steps if FAULT_AT <= _t(s) < stop]
    purged = sum(s["authority"] == "operator" for s in window)
    commanded = sum(s["authority"] == "operator" and np.allclose(s["proposal"], s["base_action"], atol=1e-6)
                    for s in window)
    leaked = sum(s["authority"] == "policy" for s in window) + sum(
        s["authority"] == "operator" for s in steps if not FAULT_AT <= _t(s) < stop)
    after = sum(s["authority"] == "policy" and s["checkpoint_version"] == 1 for s in steps if _t(s) >= stop)
    kinds = [e["kind"] for e in read_topics(path).get(AUTHORITY_TOPIC, [])]
    ok = (purged == TAKEOVER_STEPS and commanded == purged and leaked == 0 and after > 0
          and tuple(kinds) == TAKEOVER_TIMELINE)
    return _result(ok, f"takeover at step {FAULT_AT}, handback at {stop}: {purged} of {TAKEOVER_STEPS} candidate "
                       f"proposals purged for the operator's commands ({commanded} arrived intact), {leaked} steps "
                       f"with the wrong holder, the candidate acted on {after} steps after; timeline {kinds}",
                   purged=purged, leaked=leaked, policy_after=after, purge_events=kinds.count("policy_queue_purge"))


def rollback_test(setup: _Setup, baseline_file: str) -> dict:
    """The rollback comes while the candidate steers: two steps after its proposals first differ
    from the baseline's on this seed (before that, a rollback could not be told from none)."""
    rollback, baseline_policy, why = _rollback_checkpoint(setup, baseline_file)
    if rollback is None:
        return _result(False, why, restored=0)
    obs_dim, act_dim = dims(setup.cfg)

    def in_process(name: str, handover_at: int | None) -> list[dict]:
        slot = PolicySlot(obs_dim, act_dim, setup.cfg.transport.max_message_bytes, setup.candidate_net, 1,
                          setup.vision)
        hooks = [] if handover_at is None else [Handover(slot, handover_at, baseline_policy)]
        return _run(setup, name, slot, lambda loop: hooks)[0]

    alone = in_process("rollback-candidate-alone", None)
    differs = [_t(s) for s in alone if not np.allclose(s["proposal"], s["base_action"], atol=1e-6)]
    at = differs[0] + 2 if differs else len(alone)
    if at > len(alone) - 3:
        return _result(False, f"on seed {setup.seed} the candidate's proposals equal the baseline's until step "
                              f"{at - 2} of {len(alone)}: a rollback there could not be told from none", restored=0)
    slot = setup.slot()
    steps, _ = _run(setup, "rollback", slot, lambda loop: [
        CheckpointFeed(setup.bus, {0: [setup.candidate], at: [rollback]})])
    reference = in_process("rollback-reference", at)
    same = lambda a, b: a["sent"] == b["sent"] and a["next_obs"] == b["next_obs"]  # noqa: E731
    after = [(s, r) for s, r in zip(steps, reference) if _t(s) >= at]
    restored = sum(same(s, r) for s, r in after)
    # Had the rollback not taken, the candidate would have gone on differently: the test can fail.
    would_differ = sum(not same(c, r) for c, r in zip(alone, reference) if _t(c) >= at)
    same_length = len(steps) == len(reference)
    ok = same_length and bool(after) and restored == len(after) and would_differ > 0
    return _result(ok, f"rollback checkpoint v2 ({why}) sent at step {at}, two steps after the candidate's proposals "
                       f"first differed from the baseline's: {restored} of {len(after)} later steps equal, sent "
                       "action and next state, to a reference run on the same seed where the approved baseline "
                       f"took over at step {at}; without the rollback the candidate would have differed on "
                       f"{would_differ} of them" + ("" if same_length else
                                                    f"; episodes of {len(steps)} and {len(reference)} steps"),
                   restored=restored, after_rollback=len(after), rollback_step=at, would_differ=would_differ)


def _rollback_checkpoint(setup: _Setup, baseline_file: str) -> tuple[CheckpointMessage | None, PolicyNet | None, str]:
    """The approved baseline as a checkpoint in the candidate's action space (version 2), the policy
    the reference run hands over to, and what it is; (None, None, why not) when it cannot be sent."""
    mode, net = setup.cfg.actor.mode, setup.candidate_net
    over_act = (bool(baseline_file) and is_chunk_policy(baseline_file) and mode == "residual"
                and setup.cfg.actor.residual_base == "act"
                and Path(setup.cfg.actor.base_checkpoint).resolve() == Path(baseline_file).resolve())
    if over_act:  # the residual's base is the approved checkpoint itself
        weights = {k: (np.zeros_like(v) if k.startswith("mean.") else v) for k, v in net.weights().items()}
        return (CheckpointMessage(2, net.architecture(), weights), None,
                f"the approved checkpoint {Path(baseline_file).name} as a residual with δa = 0")
    if not baseline_file:
        if mode != "residual":
            return None, None, (f"the approved baseline is the nominal skill, which a candidate in {mode!r} mode "
                                "cannot be rolled back to over the bus (only a residual's δa = 0 expresses it)")
        weights = {k: (np.zeros_like(v) if k.startswith("mean.") else v) for k, v in net.weights().items()}
        return CheckpointMessage(2, net.architecture(), weights), None, "the nominal skill as a residual with δa = 0"
    base_net, _, _ = load_policy(Path(baseline_file))
    base_actor = config_for_policy(setup.cfg, baseline_file).actor
    if base_actor.mode != mode or (base_net.obs_dim, base_net.act_dim) != dims(setup.cfg):
        return None, None, (f"the approved baseline {baseline_file} ({base_actor.mode}, {base_net.obs_dim}→"
                            f"{base_net.act_dim}) is not in the candidate's action space ({mode}, "
                            f"{dims(setup.cfg)[0]}→{dims(setup.cfg)[1]}): no rollback over the bus")
    # A checkpoint swap keeps the actor's composition: the baseline acts as approved only if that is its own.
    differ = [k for k in _COMPOSITION if getattr(base_actor, k) != getattr(setup.cfg.actor, k)]
    if differ:
        return None, None, (f"the approved baseline {Path(baseline_file).name} composes its actions differently from "
                            "the candidate's actor (" + ", ".join(f"actor.{k} {getattr(base_actor, k)!r} against "
                            f"{getattr(setup.cfg.actor, k)!r}" for k in differ) + "): a checkpoint swap would not "
                            "restore the baseline's behaviour")
    return (CheckpointMessage(2, base_net.architecture(), base_net.weights()), base_net,
            f"the approved checkpoint {Path(baseline_file).name}")


def run_fault_tests(cfg: HilConfig, baseline_file: str, candidate_file: str, slice_name: str, out_dir: Path,
                    seed: int, parts: FaultParts = FaultParts()) -> dict:
    """The four tests on `candidate_file` in DIR/shadow/faults/; {name: result}."""
    out_dir = Path(out_dir)
    cand_cfg = config_for_policy(cfg, candidate_file)
    net = load_policy(Path(candidate_file))[0]
    bus = FaultBus(cfg, out_dir / "bus-keys")
    try:
        from hil.vision import image_features_of

        setup = _Setup(cand_cfg, slice_name, seed, out_dir, bus, parts,
                       CheckpointMessage(1, net.architecture(), net.weights()), net, image_features_of(cand_cfg))
        tests = {"stale": stale_test, "reorder": reorder_test, "handoff": handoff_test,
                 "rollback": lambda st: rollback_test(st, baseline_file)}
        if cand_cfg.actor.mode == "residual" and cand_cfg.actor.residual_base == "act":
            tests = {"stale": stale_test, "stale-chunk": stale_chunk_test, **tests}
        results = {}
        with one_torch_thread():  # as every rollout: intra-op threads only queue on a busy host
            for name, test in tests.items():
                result = {**test(setup), "seed": setup.seed}
                if not result["pass"]:  # once more, on the next seed (a short episode, a late step on a busy host)
                    result = {**test(replace(setup, seed=setup.seed + 1)), "seed": setup.seed + 1, "attempts": 2}
                results[name] = result
        refused = bus.refused()
    finally:
        bus.close()
    for result in results.values():
        result["counts"]["bus_refused"] = sum(refused.values())
    return results
