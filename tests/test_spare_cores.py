"""An arm's evaluation on a core the block left idle (`hil.budgets.arms.spare`): the same
episodes, watched episodes and row as in one process; the helper's CPU charged to the arm;
the count of idle cores kept by the block as its arms end."""

import multiprocessing as mp
import os
import time
from dataclasses import replace

import pytest

from hil.budgets.arms.spare import SpareCores, evaluate_sharing
from hil.config import load_config
from hil.seeds import seed_range

from test_beside import NO_DEADLINE, _steps


def _cfg():
    return load_config(overrides=["cell.slice=tight-offset", NO_DEADLINE])


def _watched(cfg, out):
    from hil.budgets.arms.watched import watched_evaluation

    return watched_evaluation, (cfg, cfg, "", "tight-offset", 2, out, None, 0), {}


def test_an_evaluation_hands_the_later_episodes_and_the_watched_ones_to_a_spare_core_and_writes_the_same_files(tmp_path):
    from hil.actors.evaluate import evaluate

    cfg, seed0 = _cfg(), seed_range("evaluation").start
    one = evaluate(cfg, "", "tight-offset", 8, seed0, tmp_path / "one" / "eval")
    takeovers = _watched(cfg, tmp_path / "one" / "watched")
    takeovers = takeovers[0](*takeovers[1])
    spare, lines, seen = SpareCores(mp.get_context("spawn").Value("i", 1)), [], []
    shared = evaluate_sharing(spare, "arm", cfg, "", "tight-offset", 8, seed0, tmp_path / "two" / "eval",
                              lambda i, n, k: seen.append((i, n)), watched=_watched(cfg, tmp_path / "two" / "watched"),
                              watched_episodes=2, echo=lines.append, slice_episodes=2, min_handed=2)
    use = shared.helper
    assert use is not None and use.episodes == 3 and use.watched and use.cpu_s > 0, use  # (8 - 2) // 2 handed
    assert lines == ["arm: episodes 6–8 and the watched ones handed to a spare core"]
    assert spare.value.value == 1  # the helper's core given back
    assert replace(shared.row, policy=one.policy, mean_steps=one.mean_steps) == one
    assert shared.row.mean_steps == pytest.approx(one.mean_steps) and shared.watched == takeovers
    assert 0 < one.successes < 8  # episodes that differ: a seed mix-up would show
    assert seen[-1] == (8, 8)
    for part, names in (("eval", [f"ep-{i:06d}.mcap" for i in range(1, 9)]), ("watched", None)):
        a, b = _steps(tmp_path / "one" / part), _steps(tmp_path / "two" / part)
        assert sorted(a) == sorted(b) and (names is None or sorted(a) == names)
        for name in a:
            assert a[name] == b[name], (part, name)


def test_without_a_spare_core_nothing_is_handed_and_a_block_less_run_evaluates_in_one_piece(tmp_path):
    cfg, seed0 = _cfg(), seed_range("evaluation").start
    calls = []
    busy = SpareCores(mp.get_context("spawn").Value("i", 0))
    shared = evaluate_sharing(busy, "arm", cfg, "", "tight-offset", 4, seed0, tmp_path / "a",
                              lambda i, n, k: calls.append(i), slice_episodes=2, min_handed=1)
    assert shared.helper is None and shared.row.episodes == 4 and calls == [1, 2, 3, 4]
    assert busy.value.value == 0
    alone = evaluate_sharing(SpareCores(), "arm", cfg, "", "tight-offset", 4, seed0, tmp_path / "b",
                             slice_episodes=2, min_handed=1)
    assert alone.helper is None and alone.row == replace(shared.row, mean_steps=alone.row.mean_steps)
    assert not SpareCores().claim()


def test_an_arm_that_used_a_spare_core_is_charged_its_cpu_and_records_it(tmp_path, monkeypatch):
    from hil.actors.evaluate import evaluate
    from hil.budgets.arms import spare as spare_module
    from hil.budgets.arms.runners import run_arm

    from test_arms import _ctx

    monkeypatch.setattr(spare_module, "SLICE_EPISODES", 2)
    monkeypatch.setattr(spare_module, "MIN_HANDED", 2)
    ctx = _ctx(tmp_path, episodes=6)
    ctx = replace(ctx, cfg=load_config(overrides=[f"cell.slice={ctx.card.failure_slice}", NO_DEADLINE]),
                  card=replace(ctx.card, arms=replace(ctx.card.arms, supervised_episodes=0)),
                  spare=SpareCores(mp.get_context("spawn").Value("i", 1)))
    evaluate(ctx.cfg, "", ctx.card.failure_slice, 6, seed_range("evaluation").start, tmp_path / "eval" / "baseline")
    t0 = time.process_time()
    [rec] = run_arm(ctx, "residual-zero")
    own_cpu_min = (time.process_time() - t0) / 60.0
    [use] = rec["spare_core"]
    assert use["name"] == "residual-zero" and use["episodes"] == 3 and not use["watched"]
    assert rec["details"]["identical_to_baseline"] and rec["details"]["episodes_compared"] == 6
    # charged this process's core-minutes and the helper's
    assert rec["costs"]["compute_min"] == pytest.approx(own_cpu_min + use["cpu_s"] / 60.0, rel=0.25, abs=0.002)
    assert rec["costs"]["compute_min"] > use["cpu_s"] / 60.0


def _wait(seconds):
    time.sleep(seconds)
    return seconds


def test_the_block_offers_every_core_no_arm_uses_and_each_arms_core_when_it_ends():
    from hil.app.arms import ArmsInFlight, _spare_value
    from hil.proc import die_with_parent, host_cores, spawn_pool, stop_pool

    if host_cores() < 2:
        pytest.skip("one core: nothing to offer")
    pool = spawn_pool(2, die_with_parent, (os.getpid(),))
    try:
        pool.submit(int).result()
        futures = {"short": pool.submit(_wait, 0.5), "long": pool.submit(_wait, 6.0)}
        flight = ArmsInFlight([pool], futures, time.monotonic(), 1, spare=_spare_value())
        time.sleep(0.2)
        assert flight.offer_idle_cores() == host_cores() - 2
        futures["short"].result()
        deadline = time.monotonic() + 5
        while flight.spare.value < host_cores() - 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert flight.spare.value == host_cores() - 1  # the short arm's core is spare now
        assert not futures["long"].done()
        assert ArmsInFlight([pool], futures, 0.0, 1).offer_idle_cores() == 0  # no shared count: nothing offered
    finally:
        stop_pool(pool)
    done = ArmsInFlight([], {"short": futures["short"]}, 0.0, 1, spare=_spare_value())
    assert done.offer_idle_cores() == 0 and done.spare.value == 0  # nothing running: nothing to offer to


def test_a_helper_killed_mid_evaluation_leaves_its_episodes_to_the_arm_and_nothing_is_lost(tmp_path):
    from hil.actors.evaluate import evaluate

    cfg, seed0 = _cfg(), seed_range("evaluation").start
    one = evaluate(cfg, "", "tight-offset", 6, seed0, tmp_path / "one")
    before = {p.pid for p in mp.active_children()}

    def kill_the_helper(line):
        time.sleep(1.5)  # started and into its episodes
        for p in mp.active_children():
            if p.pid not in before:
                p.kill()

    spare = SpareCores(mp.get_context("spawn").Value("i", 1))
    shared = evaluate_sharing(spare, "arm", cfg, "", "tight-offset", 6, seed0, tmp_path / "two", echo=kill_the_helper,
                              slice_episodes=1, min_handed=3)
    assert shared.helper is None  # nothing ran there in the end: nothing of its CPU is charged
    assert spare.value.value == 1
    assert replace(shared.row, policy=one.policy, mean_steps=one.mean_steps) == one
    a, b = _steps(tmp_path / "one"), _steps(tmp_path / "two")
    assert sorted(a) == sorted(b) == [f"ep-{i:06d}.mcap" for i in range(1, 7)]
    for name in a:
        assert a[name] == b[name], name
