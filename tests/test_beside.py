"""Evaluations split over two processes (`hil.app.beside`): the same episodes, seeds, files and
row as one process, for the skill and for a policy file."""

from dataclasses import replace

import pytest

from hil.config import load_config
from hil.records import read_episode
from hil.seeds import seed_range

_TIMING = ("action_age_s", "queue_delay_s", "chunk_latency_s")  # wall-clock measurements, not the episode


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

    cfg = load_config(overrides=["cell.slice=tight-offset", "block.eval_workers=2"])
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
