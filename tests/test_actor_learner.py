"""Actor and learner in one process over the in-process bus: the same components as a block."""

from pathlib import Path

import numpy as np

from hil.config import load_config
from hil.records import count_mcap_steps, read_episode
from inproc import run_in_process_block


def _small_cfg(*extra):
    return load_config(overrides=[
        "cell.slice=nominal", "actor.mode=residual", "learner.warmup_transitions=100",
        "learner.checkpoint_every_updates=60", "learner.utd=1", "learner.batch_size=32",
        "learner.hidden=[32, 32]", "actor.max_lead_steps=100", *extra])


def test_in_process_block_counts_match_mcap_and_checkpoints_swap(tmp_path: Path):
    cfg = _small_cfg()
    counters, statuses = run_in_process_block(
        cfg, tmp_path, [(f"a{i}", tmp_path / "actors" / f"a{i}", 400, i) for i in range(2)])
    steps, episodes, closed = count_mcap_steps(tmp_path / "actors")
    assert steps == 800 and closed == episodes  # every episode record is closed
    assert counters["received"] == steps  # de-duplicated learner count equals the MCAP step count
    assert all(s["drained"] for s in statuses)
    assert statuses[1]["swapped_versions"], "the second actor ran after checkpoints were streamed"
    # the versions an actor swapped to are on its records
    versions = set()
    for f in (tmp_path / "actors" / "a1" / "episodes").glob("*.mcap"):
        versions.update(s["checkpoint_version"] for s in read_episode(f)[0])
    assert set(statuses[1]["swapped_versions"]) <= versions | {0}
    assert list((tmp_path / "learner" / "checkpoints").glob("policy-*.safetensors"))


def test_residual_zero_reproduces_the_nominal_skill_exactly(tmp_path: Path):
    from hil.actors.evaluate import evaluate

    cfg = _small_cfg("cell.slice=tight-offset")
    nominal = evaluate(cfg, "", "tight-offset", 3, seed0=123, out_dir=tmp_path / "nominal")
    # A residual-mode actor with no checkpoint sends δa = 0 on top of the same skill.

    from hil.actors.build import make_components
    from hil.actors.evaluate import recording_loop

    env, safety, base, slot = make_components(cfg)
    loop = recording_loop("r", env, cfg, safety, base, slot, tmp_path / "residual", 123)
    for i in range(3):
        loop.run_episode(i + 1, 123 + i)
    env.close()
    for i in range(3):
        a, _ = read_episode(tmp_path / "nominal" / f"ep-{i + 1:06d}.mcap")
        b, _ = read_episode(tmp_path / "residual" / f"ep-{i + 1:06d}.mcap")
        assert [s["sent"] for s in a] == [s["sent"] for s in b]
        assert [s["obs"] for s in a] == [s["obs"] for s in b]
        assert all(np.allclose(s["policy_action"], 0) for s in b)
    assert nominal.episodes == 3


def test_a_block_shorter_than_the_warmup_still_drains(tmp_path: Path):
    """No update ever runs, yet every transition is persisted and acknowledged."""
    cfg = _small_cfg("learner.warmup_transitions=10000", "learner.checkpoint_every_s=0.5")
    counters, (status,) = run_in_process_block(cfg, tmp_path, [("a0", tmp_path / "a0", 120, 0)], drain_timeout_s=20)
    assert status["drained"] and status["unacked_transitions"] == 0
    assert counters["received"] == 120 and counters["updates"] == 0


def test_episode_clock_reaches_demo_rows_replay_and_the_checkpoint(tmp_path: Path):
    """actor.episode_clock: the actor's transitions and the demo rows both end with t / horizon,
    the learner's checkpoint is one input wider, and evaluation restores the clock from it."""
    import pytest

    from hil.actors.evaluate import evaluate, record_demos
    from hil.learner.demos import demo_files, load_demo_transitions
    from hil.policy import load_policy, policy_dims

    cfg = _small_cfg("actor.episode_clock=true", f"block.demos={tmp_path / 'demos'}")
    horizon = cfg.cell.max_episode_steps
    record_demos(cfg, tmp_path / "demos", 2, seed=7)
    files = demo_files(tmp_path / "demos")
    plain = load_demo_transitions(files, "residual", cfg.actor.residual_alpha)
    clocked = load_demo_transitions(files, "residual", cfg.actor.residual_alpha, clock_horizon=horizon)
    obs_dim = policy_dims("residual", episode_clock=True)[0]
    assert clocked["obs"].shape == (len(plain["obs"]), obs_dim) == (len(plain["obs"]), plain["obs"].shape[1] + 1)
    np.testing.assert_array_equal(clocked["obs"][:, :-1], plain["obs"])
    np.testing.assert_allclose(clocked["obs"][:, -1], clocked["step"] / horizon, rtol=1e-6)
    np.testing.assert_allclose(clocked["next_obs"][:, -1], (clocked["step"] + 1) / horizon, rtol=1e-6)

    counters, (status,) = run_in_process_block(cfg, tmp_path, [("a0", tmp_path / "a0", 240, 0)])
    assert counters["received"] == 240 and status["drained"]
    newest = sorted((tmp_path / "learner" / "checkpoints").glob("policy-*.safetensors"))[-1]
    policy, _, manifest = load_policy(newest)
    assert policy.obs_dim == obs_dim and manifest["actor"]["episode_clock"] is True
    # The clock is restored from the manifest: a config without it still evaluates the policy.
    plain_cfg = _small_cfg()
    assert evaluate(plain_cfg, str(newest), "nominal", 1, seed0=5).episodes == 1
    with pytest.raises(ValueError, match="episode_clock"):
        policy_dims("policy", "Pendulum-v1", episode_clock=True)
