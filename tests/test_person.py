"""The supervisor that models a person: reaction delay, patience, handback at engagement,
corrections the residual can express, trust that tapers, fatigue and rests, and the
config's refusals."""

from pathlib import Path

import numpy as np
import pytest

from hil.cell.layout import STATE_DIM, TCP_IN_FIXTURE, wrist_force_n
from hil.config import ConfigError, SupervisorConfig, load_config
from hil.messages import ActorState
from hil.operator.person import PersonSupervisor

BASE = (0.1, -0.1, -0.5, 0.0)


def _state(episode, step, dx=0.0, dz=0.002, force=0.0, alpha=0.5, authority="policy"):
    true = np.zeros(STATE_DIM, np.float32)
    true[TCP_IN_FIXTURE] = (dx, 0.0, dz, 0.0)
    return ActorState("a0", episode, step, "insert", authority, False, force, 0.0, np.zeros(STATE_DIM, np.float32),
                      true, {}, BASE, alpha)


def _person(**kw):
    cfg = SupervisorConfig(**{"reaction_steps_mean": 3.0, "reaction_steps_sd": 0.0, "attention": 1.0,
                              "min_willingness": 1.0, "patience_steps": 5, **kw})
    return PersonSupervisor("op-a0", cfg, seed=1)


def _run(person, states):
    """(step, kinds, action) per state, the authority following the person's own messages."""
    out, holding = [], False
    for st in states:
        if holding:
            st = ActorState(**{**st.__dict__, "authority": "operator"})
        msgs = person.on_state(st)
        kinds = [m.kind for m in msgs]
        holding = (holding or "takeover" in kinds) and "handback" not in kinds
        out.append((st.step, kinds, next((m.action for m in msgs if m.kind == "action"), None)))
    return out


def test_the_person_waits_out_patience_then_reacts_after_the_delay():
    person = _person()
    rows = _run(person, [_state(1, t, dx=0.004) for t in range(20)])  # misaligned near contact from step 0
    first = next(step for step, kinds, _ in rows if "takeover" in kinds)
    # α > 0 from step 0: patience ends after step 4 (5 active steps); noticed there; 3 steps to react.
    assert first == 4 + 3
    assert all(kinds == ["watch"] for step, kinds, _ in rows if step < first)


def test_a_force_spike_needs_no_patience_but_still_a_reaction():
    person = _person(patience_steps=30)
    rows = _run(person, [_state(1, 0, force=50.0)] + [_state(1, t) for t in range(1, 10)])
    assert next(step for step, kinds, _ in rows if "takeover" in kinds) == 3


def test_handback_as_soon_as_the_peg_engages_the_chamfer_and_corrections_stay_residual():
    person = _person(patience_steps=0)
    states = [_state(1, t, dx=0.004) for t in range(6)] + [_state(1, 6, dx=0.0005, dz=-0.0015)]
    rows = _run(person, states)
    assert "takeover" in rows[3][1] and "handback" in rows[6][1]  # engaged at 1.5 mm: not at depth
    for _, _, action in rows:
        if action is not None:
            delta = (np.asarray(action) - np.asarray(BASE)) / 0.5
            assert np.all(np.abs(delta) <= 1.0 + 1e-9)  # base + α·δa with δa ∈ [−1, 1]
            assert action[0] < BASE[0]  # toward the hole: the peg is +x of it


def test_corrections_taper_as_the_policy_succeeds():
    person = _person(min_willingness=0.0, patience_steps=0)
    assert person.willingness() == 1.0
    for ep in range(1, 11):  # ten episodes the person sees end with the peg inserted
        _run(person, [_state(ep, 0), _state(ep, 1, dz=-0.006)])
    assert person.willingness() == 0.0
    rows = _run(person, [_state(11, t, dx=0.004) for t in range(10)])
    assert not any("takeover" in kinds for _, kinds, _ in rows) and person.missed["misaligned"] == 1


def test_fatigue_slows_the_reaction_and_rests_are_counted():
    person = _person(rest_every_min=100.0, fatigue_per_hour=1.0)
    fresh = person.reaction_steps()
    person.shift_steps = 36_000  # an hour on shift at 10 Hz
    assert person.fatigue == pytest.approx(2.0) and person.reaction_steps() == 2 * fresh
    resting = _person(rest_every_min=0.05)  # 30 steps
    _run(resting, [_state(1, t) for t in range(65)])
    assert resting.rests == 2 and resting.rest_minutes == 2 * resting.cfg.rest_min


@pytest.mark.parametrize("override", ["operator.supervisor.reaction_steps_mean=-1",
                                      "operator.supervisor.attention=1.5",
                                      "operator.supervisor.patience_steps=500",
                                      "operator.supervisor.preset=\"psychic\""])
def test_out_of_range_supervisor_parameters_are_refused_at_load(override):
    with pytest.raises(ConfigError, match="supervisor"):
        load_config(overrides=[override])


def test_the_oracles_labels_saturate_and_the_persons_do_not(tmp_path):
    from inproc import run_in_process_block

    base = ["cell.slice=tight-offset", "actor.mode=residual", "operator.mode=scripted", "learner.warmup_transitions=50",
            "learner.hidden=[32, 32]", "learner.batch_size=32", "learner.utd=1"]
    out = {}
    for preset in ("oracle", "person"):
        cfg = load_config(overrides=[*base, f'operator.supervisor.preset="{preset}"'])
        _, statuses = run_in_process_block(cfg, tmp_path / preset, [("a0", tmp_path / preset / "a0", 800, 3)])
        out[preset] = statuses[0]
    oracle, person = out["oracle"], out["person"]
    assert oracle["intervention_labels"] > 0 and oracle["saturated_labels"] / oracle["intervention_labels"] > 0.1
    assert person["intervention_labels"] > 0 and person["saturated_labels"] <= 0.02 * person["intervention_labels"]


def test_the_intervention_trend_says_falling_flat_or_rising():
    from hil.budgets.interventions import intervention_trend

    falling = [(i * 80, 1, max(0, 20 - i), 80, True) for i in range(1, 21)]
    flat = [(i * 80, 1, 10 + (i % 2), 80, True) for i in range(1, 21)]
    assert intervention_trend(falling)["direction"] == "falling" and intervention_trend(falling)["slope"] < 0
    assert intervention_trend(flat)["direction"] == "flat"
    assert intervention_trend([(i * 80, 1, i, 80, True) for i in range(1, 21)])["direction"] == "rising"
    assert intervention_trend(falling[:2])["slope"] is None


def test_a_person_who_looks_again_lets_a_spike_that_has_passed_be():
    spike = [_state(1, 0, force=50.0)] + [_state(1, t) for t in range(1, 10)]  # one step at 50 N
    plain = _run(_person(patience_steps=30), spike)
    assert any("takeover" in kinds for _, kinds, _ in plain)  # reacts 3 steps later to a spike long gone
    person = _person(patience_steps=30, recheck_before_acting=True)
    rows = _run(person, spike)
    assert not any("takeover" in kinds for _, kinds, _ in rows) and person.missed == {"force_spike:passed": 1}
    lasting = [_state(1, t, force=50.0) for t in range(10)]  # a spike that lasts is still taken over
    assert next(step for step, kinds, _ in _run(_person(patience_steps=30, recheck_before_acting=True), lasting)
                if "takeover" in kinds) == 3


def test_reaction_delay_and_patience_show_at_the_takeovers_step_boundaries_in_mcap(tmp_path):
    """A block with a deterministic person (3-step reaction, always attentive and willing, 10
    steps of patience), read back from the actor's MCAP files. The person sees state k (after
    MCAP step k) and its first command is due at state k + 3, so it is applied at step k + 4:
    a spike-triggered takeover begins exactly 4 steps after the spike's step; any other begins
    only after the person has seen 10 states where the policy acts (α > 0), then reacted."""
    from inproc import run_in_process_block

    from hil.records import read_episode

    sets = ["cell.slice=tight-offset", "actor.mode=residual", "operator.mode=scripted", "learner.warmup_transitions=50",
            "learner.hidden=[32, 32]", "learner.batch_size=32", "learner.utd=1",
            "operator.supervisor.reaction_steps_sd=0.0", "operator.supervisor.attention=1.0",
            "operator.supervisor.min_willingness=1.0", "operator.supervisor.patience_steps=10",
            "operator.supervisor.fatigue_per_hour=0.0",
            # 25 N, not the default 35 N: since the walls are solid everywhere (the midphase fix), an
            # early policy's peak force per episode spreads over 22-80 N, so 35 N saw 0-1 spikes a run
            # (0 on CI) while 25 N sees 7-9 spikes and 10-11 patience takeovers, both kinds with margin.
            "operator.supervisor.force_spike_n=25.0"]
    cfg = load_config(overrides=sets)
    run_in_process_block(cfg, tmp_path, [("a0", tmp_path / "a0", 1200, 5)])
    spike_n = cfg.operator.supervisor.force_spike_n
    acting = ("descend", "insert", "search")  # the phases where α > 0 (actor.residual_alpha)
    spikes = corrections = 0
    for f in sorted((tmp_path / "a0" / "episodes").glob("ep-*.mcap")):
        steps, _ = read_episode(f)
        authority = [s["authority"] for s in steps]
        for i, s in enumerate(steps):
            if authority[i] not in ("operator", "hold") or (i and authority[i - 1] != "policy"):
                continue  # not the first step of a takeover
            before = steps[:i]
            onset = [k for k in range(i) if before[k]["force_n"] > spike_n and (k == 0 or before[k - 1]["force_n"] <= spike_n)]
            if i - 4 in onset:
                spikes += 1  # a spike's onset (no patience), acted on after the reaction
                continue
            # MCAP steps 1..i are the states 0..i-1 the person saw: at least 10 acting ones by the
            # state it noticed at, plus the 2 steps between that state and the command's step.
            active = sum(b["phase"] in acting for b in before)
            assert active >= 10 + 3 - 1, (f.name, s["step"], active)
            corrections += 1
        assert not any(a != "policy" for a in authority[:3]), f.name  # nobody reacts inside 3 steps of a reset
    assert spikes > 0 and corrections > 0, (spikes, corrections)


def _askew_state(episode, step, dyaw, dz=0.001, force=10.0, alpha=0.5):
    true = np.zeros(STATE_DIM, np.float32)
    true[TCP_IN_FIXTURE] = (0.0, 0.0, dz, dyaw)
    return ActorState("a0", episode, step, "insert", "policy", False, force, 0.0, np.zeros(STATE_DIM, np.float32),
                      true, {}, BASE, alpha)


def test_a_part_seen_askew_is_turned_toward_the_hole_while_pressing_once_it_touches():
    person = _person(patience_steps=0, perception_sd_rad=0.0)
    free = _run(person, [_askew_state(1, t, dyaw=0.08, force=0.0) for t in range(8)])
    assert all(kinds == ["watch"] for _, kinds, _ in free)  # no contact yet: the person waits
    person = _person(patience_steps=0, perception_sd_rad=0.0)
    rows = _run(person, [_askew_state(1, t, dyaw=0.08) for t in range(6)]
                + [_askew_state(1, 6, dyaw=0.005, dz=-0.0015)])
    assert "takeover" in rows[3][1] and person.triggers == {"askew": 1}
    actions = [np.asarray(a) for _, _, a in rows if a is not None]
    assert actions and all(a[3] < BASE[3] for a in actions)  # the part's +yaw turned back: on the defect's axis
    assert all(a[2] == pytest.approx(BASE[2]) for a in actions)  # the skill keeps pressing
    assert all(np.all(np.abs((a - np.asarray(BASE)) / 0.5) <= 1 + 1e-9) for a in actions)  # the residual's range
    assert "handback" in rows[6][1]  # seated and square


def test_on_the_askew_slice_the_persons_corrections_turn_the_real_part_into_the_hole():
    """The real cell: the nominal skill as base, the person watching what a person at the cell
    sees (the part itself), its commands sent while it holds the controls."""
    from hil.cell.env import InsertionCellEnv
    from hil.cell.skill import NominalSkill

    # the experiment's skill holds its yaw in contact
    cfg = load_config(Path(__file__).resolve().parent.parent / "hil" / "configs" / "part-tolerance.toml").cell
    env = InsertionCellEnv(cfg)
    person = PersonSupervisor("op-a0", SupervisorConfig(attention=1.0, min_willingness=1.0), cfg.action, seed=4)
    seeds = []
    for seed in range(80):  # parts turned well past the 0.05 rad the clearance admits
        env.reset(seed=seed)
        if abs(env.part_offset[2]) > 0.07 and len(seeds) < 6:
            seeds.append(seed)
    alone = helped = 0
    yaw_moves = []
    for episode, seed in enumerate(seeds):
        for supervised in (False, True):
            obs, _ = env.reset(seed=seed)
            skill, holding = NominalSkill(cfg.action, cfg.skill), False
            for t in range(cfg.max_episode_steps):
                base = skill.act(obs["state"])
                action = base
                if supervised:
                    st = ActorState("a0", 2 * episode + 1, t, skill.phase_name, "operator" if holding else "policy",
                                    False, wrist_force_n(obs["state"]), 0.0, obs["state"],
                                    env.true_state(), {}, tuple(float(v) for v in base), 1.0)
                    msgs = person.on_state(st)
                    kinds = [m.kind for m in msgs]
                    holding = (holding or "takeover" in kinds) and "handback" not in kinds
                    sent = next((m.action for m in msgs if m.kind == "action"), None)
                    if holding and sent is not None:
                        action = np.asarray(sent, np.float32)
                        yaw_moves.append((float(env.true_state()[TCP_IN_FIXTURE][3]), float(action[3] - base[3])))
                obs, _, terminated, truncated, info = env.step(action)
                if terminated or truncated:
                    break
            if supervised:
                helped += info["is_success"]
            else:
                alone += info["is_success"]
    env.close()
    assert person.triggers.get("askew", 0) >= 3
    # every yaw correction turns against the part's yaw error as the person saw it
    signed = [np.sign(err) * move for err, move in yaw_moves if abs(err) > 0.02]
    assert signed and np.mean(np.array(signed) < 0) > 0.9
    assert helped >= alone + 3, (alone, helped)
