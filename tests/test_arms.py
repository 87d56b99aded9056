"""The cheaper arms (issue 18) on the real cell: residual zero, the touch probe, the tuning
search's admissible set, the instability fallback, offline refinement against BC, the
card's refusals, a failing arm beside the others, and the verdict's NO_RL route."""

from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import hil
from hil.seeds import seed_range
from hil.budgets.arms.plan import ArmsPlan, TunableParam, TuningPlan, validate_arms
from hil.budgets.card import DEFAULT_CARD, load_card
from hil.cell.protocol import adaptable_cell_of
from hil.config import CellConfig, ConfigError, ControllerConfig, load_config
from hil.budgets.arms.tuning import Admissible, tune
from hil.safety import SafetyLayer

PARAMS = load_card(DEFAULT_CARD).arms.tuning.params


def _ctx(tmp_path, episodes=4, **arms):
    from hil.app.arms import arm_context as ArmContext

    from hil.budgets.arms.plan import CorrectionsPlan

    card = load_card(DEFAULT_CARD)
    arms = {"corrections": CorrectionsPlan(watched_episodes=3), **arms}  # a test-sized watch of the baseline
    card = replace(card, eval_episodes=episodes, arms=replace(card.arms, **arms))
    cfg = replace(load_config(), cell=replace(load_config().cell, slice=card.failure_slice))
    return ArmContext(tmp_path, tmp_path, cfg, card, lambda line: None)


def test_residual_zero_reproduces_the_baseline_bit_for_bit(tmp_path):
    from hil.actors.evaluate import evaluate
    from hil.budgets.arms.runners import arm_residual_zero

    ctx = _ctx(tmp_path, episodes=4)
    evaluate(ctx.cfg, "", ctx.card.failure_slice, 4, seed_range("evaluation").start, tmp_path / "eval" / "baseline")
    [rec] = arm_residual_zero(ctx)
    d = rec["details"]
    assert d["episodes_compared"] == 4 and d["identical_to_baseline"], d
    from hil.records import STEP_TOPIC, read_topics

    zero = read_topics(tmp_path / "eval" / "residual-zero" / "ep-000001.mcap")[STEP_TOPIC]
    assert zero and all(s["policy_action"] == [0.0, 0.0, 0.0, 0.0] for s in zero)  # it did run as a residual
    # the comparison can fail: a baseline recorded on other seeds is told apart
    other = tmp_path / "other"
    evaluate(ctx.cfg, "", ctx.card.failure_slice, 4, seed_range("evaluation").start + 1, other / "eval" / "baseline")
    [rec] = arm_residual_zero(replace(ctx, run_dir=other, out=other))
    assert not rec["details"]["identical_to_baseline"] and rec["details"]["differing_episodes"]


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=len(PARAMS), max_size=len(PARAMS)))
def test_no_unit_point_maps_outside_the_admissible_set(xs):
    values, clipped = Admissible(PARAMS).from_unit(np.array(xs))
    for p in PARAMS:
        assert p.low <= values[p.name] <= p.high
    outside = [p.name for p, x in zip(PARAMS, xs) if not (np.isfinite(x) and 0.0 <= x <= 1.0)]
    assert clipped == outside


@settings(max_examples=5, deadline=None)
@given(st.integers(0, 10_000))
def test_the_cma_es_search_never_asks_outside_the_admissible_set(seed):
    seen = []

    def objective(values):
        seen.append(values)
        return float(np.random.default_rng(len(seen)).normal()), "random"

    plan = TuningPlan(params=PARAMS, population=4, generations=3, seed=seed)
    result = tune(load_config(), plan, "tight-offset", (), objective=objective)
    assert len(seen) == 1 + 4 * 3
    for values in seen + [result.best]:
        assert all(p.low <= values[p.name] <= p.high for p in PARAMS)


def test_the_instability_fallback_restores_approved_gains_in_the_same_step():
    env = gym.make(hil.ENV_ID, config=CellConfig(slice="nominal", gain_guard_swing_n=5.0), disable_env_checker=True)
    cell = adaptable_cell_of(env)
    env.reset(seed=3)
    approved = cell.approved_gains
    assert cell.set_gains(replace(ControllerConfig(), stiffness_pos=3000.0, damping_pos=-60.0))  # a destabilizing gain
    model, acts = env.unwrapped.model, env.unwrapped.controller._acts
    for _ in range(80):
        *_, term, _, info = env.step(np.array([0.0, 0.0, 0.0, 0.0], np.float32))
        if info["record"].gain_fallback:
            break
    assert info["record"].gain_fallback and "swung" in info["record"].gain_fallback
    assert cell.gains == approved  # restored on the step that saw the oscillation ...
    assert np.all(model.actuator_biasprm[acts, 2][:3] == -approved.damping_pos)  # ... in the model itself
    assert not cell.set_gains(replace(approved, stiffness_pos=4000.0))  # held for the rest of the episode
    env.reset(seed=4)
    assert cell.gain_fallback == "" and cell.set_gains(replace(approved, stiffness_pos=4000.0))
    env.close()


def test_the_touch_probe_recovers_a_known_calibration_offset():
    from hil.budgets.arms.probe import touch_probe

    env = gym.make(hil.ENV_ID, config=CellConfig(slice="tight-offset"), disable_env_checker=True)
    cell = adaptable_cell_of(env)
    known = (0.0025, -0.0015, 0.015)  # m, m, rad: a bumped camera
    cell.recalibrate((-known[0], -known[1], -known[2]))  # the estimate is now off by the drift plus the epoch's error
    obs, _ = env.reset(seed=7)
    result = touch_probe(env, cell, SafetyLayer(CellConfig().safety, act_dim=4), obs)
    assert result.ok and result.contacts == 6 and result.peak_force_n < 15.0
    assert result.error_before_mm > 2.5 and result.error_after_mm < 0.3
    assert abs(result.yaw_error_after_rad) < 0.005
    cell.recalibrate(tuple(c - k for c, k in zip(result.correction, known)))
    env.reset(seed=7)
    truth, est = cell.params.fixture_pose, cell.estimate
    assert np.hypot(est[0] - truth[0], est[1] - truth[1]) < 0.0003  # the policy now sees the fixture where it is
    env.close()


def _bandit(n=4000, seed=0):
    """One-step episodes: half the actions +0.8 (reward 1), half −0.8 (reward 0). The answer is +0.8."""
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1, 1, (n, 6)).astype(np.float32)
    good = rng.random(n) < 0.5
    action = np.where(good[:, None], 0.8, -0.8) * np.ones((n, 2), np.float32)
    return {"obs": obs, "action": action.astype(np.float32), "reward": good.astype(np.float32),
            "next_obs": obs.copy(), "terminated": np.ones(n, np.float32)}


@pytest.mark.parametrize("method", ["iql", "cql"])
def test_offline_refinement_beats_bc_on_a_dataset_with_a_known_answer(method):
    import torch

    from hil.learner.bc import BCConfig, fit_bc
    from hil.budgets.arms.offline import train_offline

    data = _bandit()
    probe = torch.from_numpy(_bandit(200, seed=1)["obs"])
    bc, _ = fit_bc(data["obs"], data["action"], BCConfig(hidden=(64, 64), epochs=10))
    off = train_offline(method, data, 600, 256, (64, 64), gamma=0.99)
    with torch.no_grad():
        a_bc = torch.tanh(bc(probe)[0]).mean().item()
        a_off = torch.tanh(off.net(probe)[0]).mean().item()
    assert abs(a_bc) < 0.3  # BC averages the two modes
    assert a_off > 0.5, f"{method} picked {a_off:+.2f}, BC {a_bc:+.2f}"  # offline RL picks the rewarded one


def test_the_card_refuses_an_arm_plan_that_cannot_run(tmp_path):
    text = DEFAULT_CARD.read_text()
    inverted = text.replace('name = "controller.stiffness_pos"\nlow = 1500.0\nhigh = 4500.0',
                            'name = "controller.stiffness_pos"\nlow = 4500.0\nhigh = 1500.0')
    missing = text.replace('name = "skill.push_force_n"\nlow = 8.0\n', 'name = "skill.push_force_n"\n')
    wrong_phase = text.replace('name = "skill.hover_m"\nlow = 0.008\nhigh = 0.025\nphases = ["approach", "align"]',
                               'name = "skill.hover_m"\nlow = 0.008\nhigh = 0.025\nphases = ["insert"]')
    unknown = text.replace('run = ["residual-zero",', 'run = ["magic", "residual-zero",')
    for bad, why in ((inverted, "inverted"), (missing, "both required"), (wrong_phase, "reads it in"),
                     (unknown, "unknown arm")):
        assert bad != text
        f = tmp_path / "card.toml"
        f.write_text(bad)
        with pytest.raises(ConfigError, match=why):
            load_card(f)
    fine = TunableParam("skill.push_force_n", 5.0, 25.0, phases=("insert",))
    assert validate_arms(ArmsPlan(run=("tuning",), tuning=TuningPlan(params=(fine,)))) == []


def test_a_failing_arm_is_recorded_and_the_others_still_run(tmp_path):
    import json

    from hil.actors.evaluate import evaluate
    from hil.budgets.arms.runners import run_arm

    ctx = _ctx(tmp_path, episodes=2)
    evaluate(ctx.cfg, "", ctx.card.failure_slice, 2, seed_range("evaluation").start, tmp_path / "eval" / "baseline")
    [offline] = run_arm(ctx, "offline")  # no demos, and 3 watched episodes are far too few rows
    assert offline["status"] == "failed" and "the sources demos, baseline-corrections hold" in offline["reason"]
    [zero] = run_arm(ctx, "residual-zero")
    assert zero["status"] == "ok"
    assert json.loads((tmp_path / "arms" / "offline" / "arm.json").read_text())["status"] == "failed"


def test_arms_in_worker_processes_write_the_same_records_as_in_series(tmp_path):
    import json

    from hil.actors.evaluate import evaluate
    from hil.app.arms import run_arms
    from hil.app.stages import BlockState

    records = {}
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        ctx = _ctx(out, episodes=2, run=("offline", "residual-zero"))
        evaluate(ctx.cfg, "", ctx.card.failure_slice, 2, seed_range("evaluation").start, out / "eval" / "baseline")
        cfg = replace(ctx.cfg, block=replace(ctx.cfg.block, arm_workers=workers))
        lines = []
        after = run_arms(BlockState(cfg, out, out / "card.toml", lines.append, card=ctx.card))
        assert after.arms_in_flight is None
        records[workers] = {a: json.loads((out / "arms" / a / "arm.json").read_text()) for a in ("offline", "residual-zero")}
        assert ("2 at a time" in lines[0]) == (workers == 2)
    for arm in ("offline", "residual-zero"):
        one, two = records[1][arm], records[2][arm]
        assert (one["status"], one["reason"].replace("/w1", "")) == (two["status"], two["reason"].replace("/w2", "")), arm
    assert records[2]["residual-zero"]["status"] == "ok" and records[2]["offline"]["status"] == "failed"


def test_arms_whose_data_exist_start_beside_training_niced_and_the_rest_after_it(tmp_path):
    import json
    import os

    from hil.actors.evaluate import evaluate
    from hil.app.arms import BESIDE_TRAINING_LOG, finish_arms, start_arms, start_independent_arms
    from hil.app.stages import BlockState
    from hil.proc import cpu_layout

    ctx = _ctx(tmp_path, episodes=2, run=("residual-zero", "offline-replay"))
    evaluate(ctx.cfg, "", ctx.card.failure_slice, 2, seed_range("evaluation").start, tmp_path / "eval" / "baseline")
    cfg = replace(ctx.cfg, block=replace(ctx.cfg.block, arm_workers=2))
    lines = []
    state = start_independent_arms(BlockState(cfg, tmp_path, tmp_path / "card.toml", lines.append, card=ctx.card))
    flight = state.arms_in_flight
    assert list(flight.futures) == ["residual-zero"]  # offline-replay needs the online block's replay
    assert "beside training" in lines[-1]
    flight.futures["residual-zero"].result(timeout=120)
    [worker] = flight.pools[0]._processes.values()
    assert os.getpriority(os.PRIO_PROCESS, worker.pid) >= min(19, os.getpriority(os.PRIO_PROCESS, 0) + 10)
    layout = cpu_layout(cfg.learner.torch_threads)
    if layout:  # off the learner's core
        assert os.sched_getaffinity(worker.pid) == set(layout["others"])
    assert "arm residual-zero: done" in (tmp_path / BESIDE_TRAINING_LOG).read_text()
    state = start_arms(state)
    assert list(state.arms_in_flight.futures) == ["residual-zero", "offline-replay"]
    assert os.sched_getaffinity(worker.pid) == os.sched_getaffinity(0)  # training is over: every core
    state = finish_arms(state)
    assert state.arms_in_flight is None
    assert any(line.startswith("arm residual-zero (beside training): done") for line in lines), lines
    assert json.loads((tmp_path / "arms" / "residual-zero" / "arm.json").read_text())["status"] == "ok"
    assert json.loads((tmp_path / "arms" / "offline-replay" / "arm.json").read_text())["status"] == "failed"  # no replay


def _row(arm, route, rate, cost, n=200, dv=0.0):
    return {"arm": arm, "route": route, "status": "ok", "rate": rate, "successes": round(rate * n), "episodes": n,
            "cost": cost, "delta_v": dv, "defect_class": {"calibration": "calibration", "tuning": "controller",
                                                          "online": "—"}.get(route, "data")}


def _evidence(cand_rate, rows, base_rate=0.7):
    from hil.budgets.verdict import Evidence

    def arm(rate):
        return {"rate": rate, "successes": round(rate * 200), "episodes": 200}

    ledger = {"total": 500.0}
    gates = {g: {"pass": True, "detail": ""} for g in ("force", "stops", "stage_a", "stress", "regression", "support",
                                                          "shadow", "arms")}
    return Evidence(arm(base_rate), arm(cand_rate), ledger, None, gates=gates, arms={"rows": rows})


def test_a_cheaper_arm_that_meets_the_kpi_turns_the_verdict_to_no_rl():
    from hil.budgets.verdict import decide

    card = load_card(DEFAULT_CARD)
    rl = _row("online-rl", "online", 0.93, 200.0)
    verdict, reasons, _ = decide(card, _evidence(0.93, [rl, _row("calibration", "calibration", 0.95, 5.0)]))
    assert verdict == "NO_RL" and "calibration" in reasons[0] and "calibration defect" in reasons[0]
    # within the margin at a lower cost: NO_RL, naming the arm
    verdict, reasons, _ = decide(card, _evidence(0.88, [rl, _row("tuning", "tuning", 0.85, 50.0)]))
    assert verdict == "NO_RL" and "tuning" in reasons[0] and "controller" in reasons[0]
    # RL must beat the best cheaper arm by the card's gain, not only the baseline
    verdict, reasons, _ = decide(card, _evidence(0.88, [rl, _row("dataset", "dataset", 0.80, 150.0)]))
    assert verdict == "NO_RL" and "does not beat" in reasons[0] and "dataset" in reasons[0]
    # an offline arm outside its data's support is not credited, even above the KPI
    unsupported = {**_row("offline-iql", "offline", 0.99, 0.1), "support": {"pass": False, "detail": "outside"}}
    verdict, _, _ = decide(card, _evidence(0.97, [rl, unsupported]))
    assert verdict == "PROMOTE"
    # beating every cheaper arm clearly, with ΔV above theirs: PROMOTE
    verdict, _, _ = decide(card, _evidence(0.97, [rl, _row("dataset", "dataset", 0.75, 500.0, dv=-100.0)]))
    assert verdict == "PROMOTE"


def test_an_arm_that_meets_the_kpi_at_a_higher_cost_than_rl_is_judged_on_delta_v():
    """A probe every cycle meets the KPI but pays its cycle time each quarter: not cheaper than RL."""
    from hil.budgets.verdict import decide

    card = load_card(DEFAULT_CARD)
    rl = _row("online-rl", "online", 0.95, 400.0)
    probe = _row("calibration", "calibration", 1.00, 1300.0, dv=1700.0)  # the ledger's ΔV of the arm
    verdict, reasons, _ = decide(card, _evidence(0.95, [rl, probe]))  # RL's ΔV 500 < 1700: the probe wins
    assert verdict == "NO_RL" and "calibration" in reasons[0] and "less than it costs" in reasons[0]
    assert any("judged on ΔV" in r and "1300.0" in r for r in reasons)
    verdict, reasons, _ = decide(card, _evidence(0.95, [rl, {**probe, "delta_v": 300.0}]))
    assert verdict == "PROMOTE" and any("judged on ΔV" in r for r in reasons)
    # the same arm at a cost below RL's makes NO_RL on the KPI alone, whatever the ΔV says
    verdict, reasons, _ = decide(card, _evidence(0.95, [rl, {**probe, "cost": 300.0, "delta_v": 300.0}]))
    assert verdict == "NO_RL" and "meets the KPI" in reasons[0]


def test_hil_arm_run_refuses_a_folder_that_is_not_a_block_and_never_writes_into_a_sealed_one(tmp_path):
    import os
    import subprocess
    import sys

    from hil.config import to_toml

    def hil_arm(*args):
        return subprocess.run([sys.executable, "-m", "hil.app.cli", "arm", "run", *args], capture_output=True,
                              text=True, env={**os.environ, "PYTHONSAFEPATH": "1"}, timeout=120)

    r = hil_arm("calibration", "--run", str(tmp_path))
    assert r.returncode == 2 and "not a block folder" in r.stderr and "Traceback" not in r.stderr
    (tmp_path / "config.toml").write_text(to_toml(load_config()))
    (tmp_path / "card.toml").write_text(DEFAULT_CARD.read_text())
    (tmp_path / "evidence.sha256.json").write_text("{}")
    r = hil_arm("calibration", "--run", str(tmp_path))
    assert r.returncode == 2 and "sealed" in r.stderr and not (tmp_path / "arms").exists()
    r = hil_arm("magic", "--run", str(tmp_path))
    assert r.returncode == 2 and "invalid choice" in r.stderr


def test_arms_still_running_when_a_block_fails_are_stopped_not_waited_for(tmp_path):
    import time

    from hil.app.arms import start_arms
    from hil.app.stages import BlockState

    ctx = _ctx(tmp_path, episodes=200, run=("residual-zero", "calibration"))  # minutes in series
    cfg = replace(ctx.cfg, block=replace(ctx.cfg.block, arm_workers=2))
    flight = start_arms(BlockState(cfg, tmp_path, tmp_path / "card.toml", lambda m: None, card=ctx.card)).arms_in_flight
    processes = list(flight.pools[0]._processes.values()) if flight.pools[0]._processes else []
    assert processes
    t0 = time.monotonic()
    flight.abort()
    while any(p.is_alive() for p in processes) and time.monotonic() - t0 < 10:
        time.sleep(0.05)  # (the pool's own thread joins them too: poll rather than join)
    assert not any(p.is_alive() for p in processes), time.monotonic() - t0
    assert not (tmp_path / "arms" / "calibration" / "arm.json").exists()  # stopped before it finished


# -- issue 29: the data contract, competence, one cause --------------------------------------------

def _dataset_block(tmp_path, zero_obs=False):
    """A folder with 8 recorded demos (their observations zeroed for a broken arm) and a baseline."""
    from hil.actors.evaluate import evaluate, record_demos
    from hil.records import EpisodeRecord, EpisodeWriter, StepRecord, read_episode

    ctx = _ctx(tmp_path, episodes=20, supervised_episodes=0,
               dataset=replace(load_card(DEFAULT_CARD).arms.dataset, epochs=30, competence_episodes=20))
    ctx = replace(ctx, cfg=replace(ctx.cfg, actor=replace(ctx.cfg.actor, mode="residual", residual_base="nominal")))
    record_demos(ctx.cfg, tmp_path / "recorded", 8, seed=seed_range("demos").seed(0, 0))
    for f in sorted((tmp_path / "recorded").glob("*.mcap")):
        steps, ep = read_episode(f)
        w = EpisodeWriter(tmp_path / "demos" / f.name)
        for s in steps:
            if zero_obs:
                s = {**s, "obs": [0.0] * len(s["obs"]), "next_obs": [0.0] * len(s["next_obs"])}
            w.write_step(StepRecord(**s))
        w.close(EpisodeRecord(**ep))
    evaluate(ctx.cfg, "", ctx.card.failure_slice, 20, seed_range("evaluation").start, tmp_path / "eval" / "baseline")
    return ctx


def _table(ctx):
    from hil.budgets.arms.table import attribution
    from hil.budgets.report import arm_stats, blinded_evaluation

    peak, period = ctx.card.thresholds.peak_force_n, ctx.period
    scored = blinded_evaluation(ctx.out / "eval", peak, period)
    score = lambda folder: blinded_evaluation(ctx.out / folder, peak, period)  # noqa: E731
    base = arm_stats(sorted((ctx.out / "eval" / "baseline").glob("*.mcap")), peak, period)
    return attribution(ctx.card, ctx.out, scored, base, None, score=score), base


@pytest.mark.slow
def test_the_dataset_arm_on_demos_alone_reproduces_its_source_and_demo_features_match_the_actor(tmp_path):
    from hil.budgets.arms.runners import arm_dataset

    ctx = _dataset_block(tmp_path)
    [rec] = arm_dataset(ctx)
    agree = rec["details"]["observation_agreement"]
    assert agree["agree"] and agree["rows"] > 100, agree  # every field, the phase one-hot in search included
    import json

    (tmp_path / "arms" / "dataset" / "arm.json").write_text(json.dumps(rec, default=float))
    table, _ = _table(replace(ctx, card=replace(ctx.card, arms=replace(ctx.card.arms, run=("dataset",)))))
    row = next(r for r in table["rows"] if r["arm"] == "dataset")
    checks = {c["name"]: c for c in row["competence"]["checks"]}
    reproduce = [c for name, c in checks.items() if name.startswith("demos-only BC reproduces")]
    assert len(reproduce) == 2 and all(c["pass"] for c in reproduce), reproduce  # failure slice and nominal
    assert row["competence"]["pass"]


@pytest.mark.slow
def test_a_dataset_arm_on_zeroed_observations_is_incompetent_and_the_verdict_names_it(tmp_path):
    import json

    from hil.budgets.arms.runners import arm_dataset
    from hil.budgets.verdict import decide_with_cause

    ctx = _dataset_block(tmp_path, zero_obs=True)
    [rec] = arm_dataset(ctx)
    (tmp_path / "arms" / "dataset").mkdir(parents=True, exist_ok=True)
    (tmp_path / "arms" / "dataset" / "arm.json").write_text(json.dumps(rec, default=float))
    ctx = replace(ctx, card=replace(ctx.card, eval_episodes=20, arms=replace(ctx.card.arms, run=("dataset",))))
    table, base = _table(ctx)
    row = next(r for r in table["rows"] if r["arm"] == "dataset")
    assert row["competence"]["pass"] is False
    mism = rec["details"]["observation_agreement"]["mismatched_rows"]
    assert mism["base action"] > 0  # the skill on these states would not have proposed the recorded actions
    # an RL candidate that clears every gate would otherwise be credited over this arm
    better = {**base, "rate": 1.0, "successes": base["episodes"]}
    ev = _evidence(1.0, [_row("online-rl", "online", 1.0, 200.0), row], base_rate=base["rate"])
    ev = replace(ev, base={**base}, cand=better)
    verdict, reasons, changes, cause = decide_with_cause(ctx.card, ev)
    assert verdict == "REVISE" and cause == "dataset" and "incompetent" in reasons[0] and "dataset" in changes[0]


def test_an_rl_dependent_arm_never_yields_no_rl_and_an_incompetent_one_blocks_promotion():
    from hil.budgets.verdict import decide_with_cause

    card = load_card(DEFAULT_CARD)
    rl = _row("online-rl", "online", 0.97, 200.0)
    replay = {**_row("offline-replay-iql", "offline-replay", 0.99, 0.0), "rl_dependent": True, "cheaper": False}
    verdict, reasons, _, cause = decide_with_cause(card, _evidence(0.97, [rl, replay]))
    assert verdict == "PROMOTE" and cause == "online-rl"  # the replay arm is shown, never the cheaper alternative
    broken = {**_row("tuning", "tuning", 0.60, 10.0), "competence": {"pass": False, "figure": "not flattened"}}
    verdict, reasons, _, cause = decide_with_cause(card, _evidence(0.97, [rl, broken]))
    assert verdict == "REVISE" and cause == "tuning" and "not flattened" in reasons[0]
    # an incompetent arm cannot make it NO_RL either, even above the KPI; a competent one can
    high = {**_row("calibration", "calibration", 0.99, 2.0), "competence": {"pass": False, "figure": "probe off"}}
    assert decide_with_cause(card, _evidence(0.97, [rl, high]))[0] == "REVISE"
    two = [rl, _row("calibration", "calibration", 0.99, 30.0), _row("tuning", "tuning", 0.95, 20.0)]
    verdict, reasons, _, cause = decide_with_cause(card, _evidence(0.97, two))
    assert verdict == "NO_RL" and cause == "tuning" and "2 cheaper arms meet it" in reasons[0]  # lowest cost


def test_an_offline_arm_claims_a_data_defect_only_on_the_approved_dataset():
    from hil.budgets.arms.routes import defect_class

    assert defect_class("offline", ["prior"]) == "data"
    assert defect_class("offline", ["demos", "interventions"]).startswith("none claimed")
    assert defect_class("calibration") == "calibration" and defect_class("dataset", ["demos"]) == "data"


@pytest.mark.slow
def test_the_watched_residual_zero_draws_the_baselines_takeovers(tmp_path):
    from hil.budgets.arms.watched import takeovers_per_episode, watched_evaluation
    from hil.records import read_topics

    ctx = _ctx(tmp_path, episodes=4)
    nominal = replace(ctx.cfg, actor=replace(ctx.cfg.actor, mode="nominal"))
    zero = replace(ctx.cfg, actor=replace(ctx.cfg.actor, mode="residual", residual_base="nominal"))
    n_base = watched_evaluation(ctx.cfg, nominal, "", "tight-offset", 12, tmp_path / "base")
    n_zero = watched_evaluation(ctx.cfg, zero, "", "tight-offset", 12, tmp_path / "zero")
    assert n_base == n_zero > 0  # the person took over, and identically for the same episodes
    a = takeovers_per_episode(sorted((tmp_path / "base").glob("*.mcap")), read_topics)
    b = takeovers_per_episode(sorted((tmp_path / "zero").glob("*.mcap")), read_topics)
    assert a == b and a["takeovers_per_episode"] == n_base / 12


def test_the_cheaper_arms_collect_their_own_corrections_of_the_baseline_and_pay_for_the_whole_watch(tmp_path):
    """HG-DAgger's collection without any online block: the person watches the baseline on seeds
    of its own; only its steps become rows, every watched step is charged; the online block's
    interventions are RL-dependent and a cheaper offline arm may not name them."""
    from hil.budgets.arms.corrections import collect_corrections, correction_rows
    from hil.budgets.arms.sources import load_sources, source_costs
    from hil.records import read_episode

    cfg = replace(load_config(), cell=replace(load_config().cell, slice="part-askew"),
                  actor=replace(load_config().actor, mode="residual", residual_base="nominal"))
    folder = tmp_path / "arms" / "corrections"
    rec = collect_corrections(cfg, "part-askew", 12, folder)
    assert rec["episodes"] == 12 and rec["takeovers"] > 0 and 0 < rec["operator_steps"] < rec["steps"]
    assert collect_corrections(cfg, "part-askew", 12, folder) == rec  # collected once, then reused
    steps = [s for f in sorted(folder.glob("*.mcap")) for s in read_episode(f)[0]]
    assert sum(s["authority"] == "operator" for s in steps) == rec["operator_steps"]
    rows = correction_rows(folder, cfg)
    assert len(rows["obs"]) == rec["operator_steps"]
    data, uses = load_sources(tmp_path, cfg, ("baseline-corrections",), corrections=folder)
    assert data["intervened"].all() and not data["demo"].any()
    assert uses == [{"name": "baseline-corrections", "transitions": rec["operator_steps"]}]
    costs, how = source_costs("baseline-corrections", tmp_path, cfg, 0.1, [], None)
    assert costs.supervision_min == pytest.approx(rec["steps"] * 0.1 / 60) and "watched 12 baseline episodes" in how
    bad = DEFAULT_CARD.read_text().replace('sources = ["demos", "baseline-corrections"]',
                                           'sources = ["demos", "interventions"]')
    f = tmp_path / "card.toml"
    f.write_text(bad)
    from hil.app import stages
    from hil.app.block import BlockError

    with pytest.raises(BlockError, match="interventions exist only because the online block ran"):
        stages.freeze_card(stages.BlockState(load_config(), tmp_path / "run", f, echo=lambda *a: None))
    assert load_card(f).arms.offline.sources == ("demos", "interventions")  # an older block's card still loads


def test_an_arm_is_charged_the_core_minutes_it_used_not_its_wall_clock(tmp_path, monkeypatch):
    # Beside training an arm runs niced and takes longer for the same work: its price must not
    # depend on where it ran.
    import time

    from hil.budgets.arms import runners
    from hil.budgets.arms.context import zero_costs

    ctx = _ctx(tmp_path, episodes=2)

    def waits(c):
        t0 = time.monotonic()
        time.sleep(0.6)  # wall-clock without compute, as when preempted
        return [c.record("residual-zero", "residual-zero", zero_costs(), t0)]

    monkeypatch.setitem(runners.RUNNERS, "residual-zero", waits)
    [rec] = runners.run_arm(ctx, "residual-zero")
    assert rec["wall_s"] >= 0.6 and rec["compute_share"] < 0.5
    assert rec["costs"]["compute_min"] < 0.5 * rec["wall_s"] / 60.0
