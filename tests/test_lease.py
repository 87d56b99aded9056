"""Metering by lease: the keeper lets actors run ahead of their meters far from every limit,
and never more than one step past a halt (Hypothesis over meters, limits, actor counts, lost,
duplicated and reordered grants). The actors' side is the real MeterLink over the in-process
bus; the keeper's is the real BudgetKeeper."""

from dataclasses import replace

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil.actors.metering import MeterLink
from hil.budgets.card import DEFAULT_CARD, load_card
from hil.budgets.keeper import BudgetKeeper
from hil.budgets.lease import lease_steps, step_bounds
from hil.codec import Rejections
from hil.config import load_config
from hil.events import HumanCharge, ResetRecord, decode_event, encode_event
from hil.inbox import Inbox
from hil.keys import Keys
from hil.messages import KeeperAck
from hil.transport import Bus

CFG = load_config()
BOUNDS = step_bounds(CFG)
PERIOD = 1.0 / CFG.cell.control_hz


def test_bounds_follow_the_cell_and_leases_shrink_near_a_limit():
    assert BOUNDS.per_step["env_steps"] == 1.0
    assert BOUNDS.per_step["force_impulse_ns"] == CFG.cell.hardware_force_limit_n * PERIOD
    far = [("env_steps", 0.0, 20_000.0), ("contact_cycles", 0.0, 2_000.0)]
    assert lease_steps(far, BOUNDS, 0, 2, 64) == 64
    near = [("env_steps", 19_990.0, 20_000.0)]
    assert lease_steps(near, BOUNDS, 0, 2, 64) == 5  # 10 steps of room for 2 actors
    assert lease_steps([("env_steps", 19_999.0, 20_000.0)], BOUNDS, 0, 2, 64) == 1
    assert lease_steps([("env_steps", 19_999.0, 20_000.0)], BOUNDS, 3, 2, 64) == 0  # another actor's lease first
    assert lease_steps(far, BOUNDS, 0, 2, 1) == 1  # leases off: one step past the meters


def _keeper(limits: dict, actors: int, max_lease: int) -> BudgetKeeper:
    budget = replace(load_card(DEFAULT_CARD).budget, **limits)
    return BudgetKeeper(budget, 55.0, BOUNDS, actors, max_lease)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(actors=st.integers(1, 4), max_lease=st.integers(1, 64), batch=st.integers(1, 16),
       env_steps=st.integers(5, 400), contact_cycles=st.integers(3, 400), force_impulse=st.floats(20.0, 3000.0),
       reset_minutes=st.floats(2.0, 200.0), human_minutes=st.floats(2.0, 200.0),
       seed=st.integers(0, 2**31 - 1))
def test_no_actor_runs_more_than_one_step_past_a_halt(actors, max_lease, batch, env_steps, contact_cycles, force_impulse,
                                                     reset_minutes, human_minutes, seed):
    import random

    rng = random.Random(seed)
    limits = {"env_steps": env_steps, "contact_cycles": contact_cycles, "force_impulse_ns": force_impulse,
              "reset_minutes": reset_minutes, "human_minutes": human_minutes}
    keeper = _keeper(limits, actors, max_lease)
    bus, keys = Bus(), Keys("lease")
    events = Inbox(decode_event, Rejections("keeper")).subscribe(bus.transport(), keys.all_events)
    halted = {f"a{i}": False for i in range(actors)}
    links = {a: MeterLink(a, bus.transport(), keys, PERIOD, supervised=True, halted=lambda a=a: halted[a],
                          batch_steps=batch) for a in halted}
    side = bus.transport()
    sent_acks: list[bytes] = []
    halt_at: float | None = None
    steps = {a: 0 for a in halted}
    names = sorted(halted)
    speed = [rng.choice((0.02, 0.2, 1.0)) for _ in names]  # some actors far slower than others
    for turn in range(400_000):  # ends at the halt; near a limit a slow actor paces the others
        a = rng.choices(names, speed)[0]
        link = links[a]
        link._read(0.0)
        roll = rng.random()
        if roll < 0.55 and not halted[a] and link.tick + 1 <= link.lease:  # the actor takes a leased step
            steps[a] += 1
            force = rng.uniform(0.0, CFG.cell.hardware_force_limit_n) if rng.random() < 0.3 else rng.uniform(0.0, 5.0)
            link.charge(1, 1 if rng.random() < 0.1 else 2 + steps[a], force, False)
            if rng.random() < 0.05:  # an episode ends in a reset with a person's time
                human = rng.uniform(0.0, CFG.resets.review_s + CFG.resets.jam_inspect_s[1])
                side.publish(keys.events(a), encode_event(ResetRecord(a, 1, "jam", "operator", "", human, "completed",
                                                                      True, True, 0, False, False, human)))
                side.publish(keys.events(a), encode_event(HumanCharge(a, 1, "reset", human, "reset:jam", 0.0)))
        elif roll < 0.85:  # the keeper drains some charges and answers
            for rec in events.drain(max_items=rng.randint(1, 8)):
                if keeper.charge(rec) is not None and halt_at is None:
                    halt_at = turn
            if keeper.halt is None:
                sent_acks.append(keeper.ack().to_bytes())
                if rng.random() < 0.7:  # a grant may be lost ...
                    side.publish(keys.keeper, sent_acks[-1])
            if len(sent_acks) > 2 and rng.random() < 0.2:  # ... or come again, late
                side.publish(keys.keeper, rng.choice(sent_acks[:-1]))
        elif halt_at is not None:  # the halt reaches an actor some time after it was decided
            halted[a] = True
            link.flush()  # as wait_turn does on a halt
        elif link.tick + 1 > link.lease and rng.random() < 0.5:  # a waiting actor resends its charges
            link.flush()
            side.publish(keys.events(a), link._last_charge)
        elif rng.random() < 0.1:
            link.flush()  # an episode's end
        if halt_at is not None and all(halted.values()):
            break
    for link in links.values():
        link.flush()
    for rec in events.drain():  # what was in flight at the end
        keeper.charge(rec)
    assert keeper.halt is not None, f"no halt in {turn} turns: {keeper.used}"
    over = keeper.overshoot()
    assert max(over.values()) <= 1, (over, keeper.halt.reason, max_lease)
    assert sum(keeper.last_tick.values()) == sum(link.tick for link in links.values())  # every step charged


def test_a_stale_or_duplicated_grant_is_ignored_and_counted():
    bus, keys = Bus(), Keys("lease")
    link = MeterLink("a0", bus.transport(), keys, PERIOD, supervised=False)
    pub = bus.transport()
    pub.publish(keys.keeper, KeeperAck({"a0": 0}, 1.0, {"a0": 40}, seq=10).to_bytes())
    pub.publish(keys.keeper, KeeperAck({"a0": 0}, 1.0, {"a0": 90}, seq=10).to_bytes())  # duplicated number
    pub.publish(keys.keeper, KeeperAck({"a0": 0}, 1.0, {"a0": 99}, seq=7).to_bytes())  # stale
    link._read(0.0)
    assert link.lease == 40 and link.stale_grants == 2
    assert link.counters()["keeper_stale_grants"] == 2
    pub.publish(keys.keeper, KeeperAck({"a0": 3}, 1.0, {"a0": 50}, seq=11).to_bytes())
    link._read(0.0)
    assert link.lease == 50 and link.metered == 3
