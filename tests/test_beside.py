"""Evaluations split over two processes (`hil.app.beside`): the same episodes, seeds, files and
row as one process, for the skill and for a policy file."""

from dataclasses import replace

import pytest

from hil.config import load_config
from hil.records import read_episode
from hil.seeds import seed_range

_TIMING = ("action_age_s", "queue_delay_s", "chunk_latency_s")  # wall-clock measurements, not the episode
# An action later than Π_C's deadline (wall clock) is held: on a loaded host a policy's first,
# slow inference changed an episode by timing, not by where it ran. Here no step is late.
NO_DEADLINE = "cell.safety.deadline_s=5.0"


def _steps(folder):
    out = {}
    for f in sorted(folder.glob("ep-*.mcap")):
        rows, record = read_episode(f)
        assert record is not None
        out[f.name] = ([{k: v for k, v in r.items() if k not in _TIMING} for r in rows], record)
    return out


def test_an_evaluation_split_over_a_worker_writes_the_same_episodes_as_one_process(tmp_path):
    from hil.actors.evaluate import evaluate
    from hil.app.beside import EvalWorker, evaluate_split

    cfg = load_config(overrides=["cell.slice=tight-offset", "block.eval_workers=2", NO_DEADLINE])
    worker = EvalWorker.start(cfg)
    if worker is None:
        pytest.skip("one core: no worker")
    try:
        seed0 = seed_range("evaluation").start
        one = evaluate(cfg, "", "tight-offset", 7, seed0, tmp_path / "one")
        two = evaluate_split(worker, cfg, "", "tight-offset", 7, seed0, tmp_path / "two")
        again = evaluate_split(worker, cfg, "", "tight-offset", 3, seed0 + 7, tmp_path / "two", episode0=7)
    finally:
        worker.close()
    assert replace(two, policy=one.policy) == one  # the same row: episodes, successes, interval, steps, reasons
    assert 0 < one.successes < 7  # a slice where the episodes differ, so a seed mix-up would show
    a, b = _steps(tmp_path / "one"), _steps(tmp_path / "two")
    assert sorted(b) == [f"ep-{i:06d}.mcap" for i in range(1, 11)] and again.episodes == 3
    for name in a:
        assert a[name] == b[name], name


def test_without_a_worker_both_calls_run_here_in_order():
    from hil.app.beside import EvalWorker, both

    order = []
    assert EvalWorker.start(load_config(overrides=["block.eval_workers=1"])) is None
    assert both(None, (order.append, ("first",), {}), (order.append, ("second",), {})) == (None, None)
    assert order == ["first", "second"]


@pytest.mark.slow  # 2 × 44 real episodes and a worker process: ~25 s
def test_stage_b_with_the_baseline_run_ahead_writes_the_same_episodes_and_leaves_no_ahead_folder(tmp_path):
    """Stage B's baseline batches queued beside training (`start_baseline_batches`) and moved into
    place by the stage: the same files, step for step, as the stage running them itself; the
    batches past the stopping rule's cap are gone."""
    import os
    from dataclasses import replace as dc_replace

    from hil.app import stages
    from hil.app.arms import ArmsInFlight
    from hil.app.regression import AHEAD_DIR, regression, start_baseline_batches, stop_baseline_batches
    from hil.budgets.card import DEFAULT_CARD, load_card
    from hil.budgets.stage_b import STAGE_B_DIR
    from hil.proc import die_with_parent, spawn_pool

    card = load_card(DEFAULT_CARD)
    card = dc_replace(card, thresholds=dc_replace(card.thresholds, regression_episodes=2, regression_batch=1))
    cfg = load_config(overrides=["cell.slice=tight-offset", "block.eval_workers=2", NO_DEADLINE])
    runs = {}
    for name in ("here", "ahead"):
        out = tmp_path / name
        lines = []
        state = stages.BlockState(cfg, out, DEFAULT_CARD, echo=lines.append, card=card, candidate_file="")
        pool = None
        if name == "ahead":
            pool = spawn_pool(1, die_with_parent, (os.getpid(),))
            state = start_baseline_batches(dc_replace(state, arms_in_flight=ArmsInFlight(
                [pool], {}, 0.0, 1, beside_training=("calibration",))))
            assert len(state.stage_b_ahead) == 2 * 11  # 2 episodes in batches of 1, 7 factors + 4 slices
            for future in list(state.stage_b_ahead.values())[:-3]:
                future.result()  # training ends when all but the last three are done
            state = stop_baseline_batches(state)
        try:
            # the approved baseline against itself: every batch is reached up to the cap
            state = regression(dc_replace(state, candidate_file=str(_zero_residual(tmp_path / "zero.safetensors"))))
        finally:
            if state.eval_worker is not None:
                state.eval_worker.close()
            if pool is not None:
                pool.shutdown()
        runs[name] = out / STAGE_B_DIR
        assert not (out / AHEAD_DIR).exists()
        if name == "ahead":  # the moved ones and those still running, whose files it waited for
            taken = int(next(line for line in lines if "episodes in" in line).split("(")[1].split()[0])
            assert 19 <= taken <= 22, lines
    folders = sorted(p.relative_to(runs["here"]) for p in runs["here"].glob("*/*"))
    assert folders == sorted(p.relative_to(runs["ahead"]) for p in runs["ahead"].glob("*/*")) and len(folders) == 22
    for folder in folders:
        a, b = _steps(runs["here"] / folder), _steps(runs["ahead"] / folder)
        assert sorted(a) == sorted(b) == ["ep-000001.mcap", "ep-000002.mcap"], folder
        for name in a:
            assert a[name] == b[name], (folder, name)


def _zero_residual(path):
    from dataclasses import asdict

    import torch

    from hil.policy import PolicyNet, save_policy

    if not path.exists():
        net = PolicyNet(33, 4, (8,))
        with torch.no_grad():
            net.mean.weight.zero_()
            net.mean.bias.zero_()
        save_policy(path, net, 1, {"actor": asdict(load_config(overrides=["actor.mode=residual"]).actor)})
    return path
