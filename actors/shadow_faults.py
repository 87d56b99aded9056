"""Stage C's fault tests' parts: their bus, the hooks that inject the faults, the factories.

The tests themselves are in `hil.actors.shadow_tests`. Each test runs one episode of the actor loop in the candidate's own mode (its slot, its
authority gate, its Π_C), with the candidate's checkpoint and every operator message sent
over a signed zenoh bus of its own (a router and three clients on loopback, the block's
users and ACL), and one injected fault:

    stale     the candidate's policy is slowed past Π_C's deadline on steps 5–9: each of
              those proposals must be rejected and the cell held (sent = 0)
    reorder   checkpoints v1 (step 0), v3 (step 3), then the older v2 (step 8): v2 must be
              refused and no step may run on it
    handoff   a supervisor takes over at step 5, commands steps 5–12 and hands back at 13:
              the candidate's proposals must be purged for exactly those steps, and it must
              act again after the handback
    rollback  the candidate acts, and two steps after its proposals first differ from the
              baseline's the rollback checkpoint (the approved baseline in the candidate's
              action space) arrives over the bus: every later step must equal, action for
              action and state for state, a reference run on the same seed in which the
              approved baseline took over there, and the candidate left alone must have
              differed from that reference (else the test could not fail)

What the actor did is counted from each test's MCAP file (DIR/shadow/faults/<test>/):
held, refused, purged, restored. `FaultParts` builds the components; a test passes only
when those parts do their job (tests/test_gates.py swaps in broken ones and sees it fail).
"""

from __future__ import annotations

import shutil
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from hil.actors.authority import AuthorityGate
from hil.actors.hooks import ActorHook, EpisodeEnd, StepStart
from hil.actors.slot import PolicySlot
from hil.config import HilConfig
from hil.keys import Keys
from hil.messages import CheckpointMessage, OperatorMessage, first_seq
from hil.policy import PolicyNet
from hil.safety import SafetyLayer
from hil.signing import block_principals, generate_block_keys
from hil.transport import bus_refusals, free_ports, loopback_endpoints, open_transport
from hil.zenoh_auth import write_users

__all__ = ["FaultParts", "FaultBus", "CheckpointFeed", "SlowPolicy", "Slowdown", "SlowChunkNet", "ChunkSlowdown",
           "ScriptedSupervisor", "Handover"]

FAULT_AT = 5  # the step at which each fault begins
EPISODE_STEPS = 30  # each test's episode is cut here: every fault has begun and ended by then
ARRIVAL_TIMEOUT_S = 10.0


@dataclass(frozen=True)
class FaultParts:
    """How each test builds the parts under test (the defaults are the actor's own)."""

    safety: Callable = lambda cfg, act_dim: SafetyLayer(cfg, act_dim=act_dim)
    slot: Callable = lambda obs_dim, act_dim, max_bytes: PolicySlot(obs_dim, act_dim, max_bytes)
    gate: Callable = lambda actor_id, cfg: AuthorityGate(actor_id, cfg)


class _Forward:
    """Stands where an inbox would on the bus: hands each sample to the current test's inbox
    and counts arrivals, so a sender can wait until its message is there."""

    def __init__(self) -> None:
        self.target = None
        self.arrived = 0
        self._cv = threading.Condition()

    def put(self, sample: tuple[str, bytes]) -> None:
        with self._cv:
            if self.target is not None:
                self.target.put(sample)
            self.arrived += 1
            self._cv.notify_all()

    def wait_for(self, n: int, timeout_s: float = ARRIVAL_TIMEOUT_S) -> bool:
        with self._cv:
            return self._cv.wait_for(lambda: self.arrived >= n, timeout_s)


class FaultBus:
    """A signed zenoh bus of its own (one router, clients for the learner, the operator and the
    actor), so the tests' messages take the block's real path: encode, sign, ACL, verify, decode."""

    def __init__(self, cfg: HilConfig, folder: Path, actor: str = "a0") -> None:
        self.actor, self.folder = actor, Path(folder)
        shutil.rmtree(self.folder, ignore_errors=True)
        principals = block_principals([actor], True)
        keyring = generate_block_keys(self.folder, principals)
        write_users(keyring, principals)
        self.keys = Keys(f"shadow{int(time.time()) % 100000}")
        base = replace(cfg.transport, block=self.keys.block, keyring=str(keyring.resolve()), shared_memory=False,
                       low_latency=False, run="")  # its own bus: no launcher, no roster
        endpoint = loopback_endpoints(free_ports(1))
        self._sessions = []
        try:
            self.router = self._open(replace(base, mode="router", listen=tuple(endpoint), connect=()), "launcher")
            client = replace(base, mode="client", listen=(), connect=tuple(endpoint))
            self.learner = self._open(client, "learner")
            self.operator = self._open(client, f"operator:{actor}")
            self.actor_side = self._open(client, f"actor:{actor}")
            self.checkpoints, self.commands = _Forward(), _Forward()
            self.actor_side.subscribe(self.keys.checkpoints, self.checkpoints)
            self.actor_side.subscribe(self.keys.operator(actor), self.commands)
            self._warm_up()
        except BaseException:
            self.close()
            raise

    def _open(self, cfg, principal: str):
        session = open_transport(cfg, principal=principal)
        self._sessions.append(session)
        return session

    def _warm_up(self) -> None:
        """Routes form a moment after the subscriptions: send until one arrives of each kind."""
        probe = CheckpointMessage(0, {}, {}).to_bytes()
        watch = OperatorMessage(f"op-{self.actor}", first_seq(), time.time(), "supervisor", "watch", -1, None)
        deadline = time.monotonic() + 3 * ARRIVAL_TIMEOUT_S
        while not (self.checkpoints.arrived and self.commands.arrived):
            if time.monotonic() > deadline:
                raise RuntimeError("Stage C: the fault tests' bus did not connect on loopback")
            self.learner.publish(self.keys.checkpoints, probe)
            self.operator.publish(self.keys.operator(self.actor), watch.to_bytes())
            time.sleep(0.05)

    def attach(self, slot: PolicySlot | None, gate: AuthorityGate | None) -> None:
        """This test's actor: checkpoints go to its slot, operator messages to its gate."""
        self.checkpoints.target = slot.inbox if slot is not None else None
        self.commands.target = gate.inbox if gate is not None else None

    def send_checkpoint(self, msg: CheckpointMessage) -> None:
        self._send(self.learner, self.keys.checkpoints, msg.to_bytes(), self.checkpoints, "checkpoint")

    def send_operator(self, msg: OperatorMessage) -> None:
        self._send(self.operator, self.keys.operator(self.actor), msg.to_bytes(), self.commands, "operator message")

    @staticmethod
    def _send(session, key: str, payload: bytes, forward: _Forward, what: str) -> None:
        n = forward.arrived + 1
        session.publish(key, payload)
        if not forward.wait_for(n):
            raise RuntimeError(f"Stage C: a {what} sent on the fault tests' bus did not arrive")

    def refused(self) -> dict[str, int]:
        return bus_refusals(self.actor_side)

    def close(self) -> None:
        for session in reversed(self._sessions):
            try:
                session.close()
            except Exception:  # noqa: BLE001 - closing what is left of a failed start
                pass
        self._sessions.clear()
        shutil.rmtree(self.folder, ignore_errors=True)  # throwaway private keys


# -- the hooks that inject the faults ----------------------------------------------------------------
class CheckpointFeed(ActorHook):
    """Before the slot's swap at the given steps: checkpoints sent through the bus, each waited
    for (the wait holds the simulated cell still, so it is no part of the action's age)."""

    RANK = {"before": 20}

    def __init__(self, bus: FaultBus, schedule: dict[int, list[CheckpointMessage]]) -> None:
        self.bus, self.schedule = bus, schedule

    def before(self, step: StepStart) -> StepStart:
        if step.t not in self.schedule:
            return step
        t0 = time.monotonic()
        for msg in self.schedule[step.t]:
            self.bus.send_checkpoint(replace(msg, published_at=time.time()))
        return replace(step, paused_s=step.paused_s + time.monotonic() - t0)


class SlowPolicy:
    """The candidate's policy, `delay_s` slower on each call."""

    def __init__(self, policy: PolicyNet, delay_s: float) -> None:
        self.policy, self.delay_s = policy, delay_s

    def act(self, *args, **kwargs) -> np.ndarray:
        time.sleep(self.delay_s)
        return self.policy.act(*args, **kwargs)


class Slowdown(ActorHook):
    """On steps [start, stop) the slot's policy computes `delay_s` late."""

    RANK = {"before": 40}

    def __init__(self, slot: PolicySlot, start: int, stop: int, delay_s: float) -> None:
        self.slot, self.start, self.stop, self.delay_s = slot, start, stop, delay_s

    def before(self, step: StepStart) -> StepStart:
        slowed = isinstance(self.slot.policy, SlowPolicy)
        if self.start <= step.t < self.stop and not slowed and self.slot.policy is not None:
            self.slot.policy = SlowPolicy(self.slot.policy, self.delay_s)
        elif step.t >= self.stop and slowed:
            self.slot.policy = self.slot.policy.policy
        return step


class SlowChunkNet:
    """An ACT base's chunk policy, `delay_s` slower on each inference."""

    def __init__(self, net, delay_s: float) -> None:
        self.net, self.delay_s = net, delay_s
        self.act_dim, self.chunk, self.obs_dim = net.act_dim, net.chunk, net.obs_dim

    def predict(self, obs: np.ndarray) -> np.ndarray:
        time.sleep(self.delay_s)
        return self.net.predict(obs)


class ChunkSlowdown(ActorHook):
    """The chunks for steps [start, stop) come `delay_s` late: the base's inference for state t
    runs after step t − 1 (hil.actors.loop.NextFeatures), so it is slowed from step start − 1."""

    RANK = {"before": 40}

    def __init__(self, executor, start: int, stop: int, delay_s: float) -> None:
        self.ex, self.start, self.stop, self.delay_s = executor, start, stop, delay_s
        self.real = executor.net

    def before(self, step: StepStart) -> StepStart:
        self.ex.net = SlowChunkNet(self.real, self.delay_s) if self.start - 1 <= step.t < self.stop - 1 else self.real
        return step


class ScriptedSupervisor(ActorHook):
    """The operator side of the handoff: at each scripted step its messages go out over the bus,
    then the actor's gate takes them at the step boundary and says who acts."""

    RANK = {"before": 30, "end": 20}

    def __init__(self, bus: FaultBus, gate: AuthorityGate, events, period_s: float,
                 script: dict[int, tuple[str, ...]]) -> None:
        self.bus, self.gate, self.events, self.period_s, self.script = bus, gate, events, period_s, script
        self.seq = first_seq()

    def before(self, step: StepStart) -> StepStart:
        t0 = time.monotonic()
        self.gate.at(step.episode, step.t, step.t * self.period_s)
        for kind in self.script.get(step.t, ()):
            self.seq += 1
            action = tuple(float(v) for v in step.base.action) if kind == "action" else None
            self.bus.send_operator(OperatorMessage(f"op-{self.bus.actor}", self.seq, time.time(), "supervisor",
                                                   kind, -1, action))
        self.gate.poll()
        authority, action = self.gate.command()
        self.events.emit(self.gate.drain_records())
        stamp = time.monotonic() - (self.gate.clock() - self.gate.action_stamp) if authority == "operator" else 0.0
        return replace(step, authority=authority, operator_action=action, command_stamp=stamp,
                       paused_s=step.paused_s + time.monotonic() - t0)

    def end(self, end: EpisodeEnd) -> EpisodeEnd:
        self.gate.at(end.episode, end.steps, end.cell_time_s)
        self.gate.end_episode()
        self.events.emit(self.gate.drain_records())
        return end


class Handover(ActorHook):
    """The reference run's rollback: the approved baseline takes the slot in-process at step `at`."""

    RANK = {"before": 20}

    def __init__(self, slot: PolicySlot, at: int, policy: PolicyNet | None) -> None:
        self.slot, self.at, self.policy = slot, at, policy

    def before(self, step: StepStart) -> StepStart:
        if step.t == self.at:
            self.slot.policy = self.policy
        return step
