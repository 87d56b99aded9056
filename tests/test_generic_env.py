"""An actor on a Gymnasium env other than the cell: env reward, info["is_success"], the same learner."""


from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from hil.records import count_mcap_steps
from hil.config import load_config
from hil.records import read_episode
from inproc import run_in_process_block


class ReachEnv(gym.Env):
    """1-D reach: success when |x| < 0.05; reward −|x|."""

    observation_space = gym.spaces.Box(-2.0, 2.0, (2,), np.float32)
    action_space = gym.spaces.Box(-0.5, 0.5, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.t = float(self.np_random.uniform(-1, 1)), 0
        return np.array([self.x, 0.0], np.float32), {}

    def step(self, action):
        self.x = float(np.clip(self.x + float(action[0]), -2, 2))
        self.t += 1
        success = abs(self.x) < 0.05
        return (np.array([self.x, self.t / 20], np.float32), -abs(self.x), success, self.t >= 20,
                {"is_success": success})


gym.register("hiltest/Reach-v0", entry_point=ReachEnv)


def test_generic_env_reward_and_success_reach_the_records(tmp_path):
    cfg = load_config(overrides=["actor.env_id=hiltest/Reach-v0", "actor.mode=policy", "actor.random_steps=200",
                                 "learner.warmup_transitions=50", "learner.checkpoint_every_updates=50",
                                 "learner.hidden=[16, 16]", "learner.batch_size=32", "learner.utd=1"])
    counters, (status,) = run_in_process_block(cfg, tmp_path, [("g0", tmp_path / "g0", 300, 0)])
    steps, episodes, _ = count_mcap_steps(tmp_path / "g0")
    assert steps == 300 == counters["received"]
    records = [s for f in sorted((tmp_path / "g0").rglob("*.mcap")) for s in read_episode(f)[0]]
    assert all(r["reward"] == r["reward_terms"]["env"] for r in records)
    assert any(r["success"] for r in records) and any(not r["success"] for r in records)
    assert status["episodes"] == episodes


@pytest.mark.slow  # a learning run (the fast tier stays under 3 minutes)
def test_learnability_success_rises_above_the_starting_policy(tmp_path):
    """A small config the learner must solve: RLPD on the 1-D reach task, in-process block."""
    from hil.actors.evaluate import evaluate

    cfg = load_config(overrides=["actor.env_id=hiltest/Reach-v0", "actor.mode=policy", "actor.random_steps=300",
                                 "learner.warmup_transitions=200", "learner.checkpoint_every_updates=200",
                                 "learner.hidden=[32, 32]", "learner.batch_size=64", "learner.utd=2",
                                 "learner.gamma=0.9", "actor.max_lead_steps=200"])
    run_in_process_block(cfg, tmp_path, [("g0", tmp_path / "g0", 2500, 1)])
    from dataclasses import asdict

    from hil.learner.rlpd import RLPDAgent
    from hil.policy import save_policy

    initial = RLPDAgent(2, 1, cfg.learner, seed=cfg.learner.seed).actor  # the policy before any update
    save_policy(tmp_path / "initial.safetensors", initial, 0, {"actor": asdict(cfg.actor)})
    policies = sorted((tmp_path / "learner" / "checkpoints").glob("policy-*.safetensors"))
    start = evaluate(cfg, str(tmp_path / "initial.safetensors"), "", 40, seed0=7000)
    final = evaluate(cfg, str(policies[-1]), "", 40, seed0=7000)
    assert final.rate > start.rate + 0.3, (start.rate, final.rate)


def test_success_from_the_return_is_judged_at_the_episode_end():
    from hil.actors.generic import GenericEnvAdapter

    env = GenericEnvAdapter(gym.make("Pendulum-v1"), "return", -1e9)  # any finished episode succeeds
    env.reset(seed=0)
    verdicts = []
    for _ in range(200):
        _, _, terminated, truncated, info = env.step(np.zeros(1, np.float32))
        verdicts.append(info["record"].verdict.success)
    assert truncated and verdicts[-1] and not any(verdicts[:-1])  # only the last step knows the return
    strict = GenericEnvAdapter(gym.make("Pendulum-v1"), "return", 0.0)  # no episode reaches return 0
    strict.reset(seed=0)
    assert not any(strict.step(np.zeros(1, np.float32))[4]["record"].verdict.success for _ in range(200))


def test_gymnasium_mujoco_envs_import_and_run_through_the_adapter():
    from hil.actors.generic import GenericEnvAdapter

    env = GenericEnvAdapter(gym.make("InvertedPendulum-v5"))  # needs gymnasium[mujoco] (imageio)
    obs, _ = env.reset(seed=0)
    obs, reward, *_ = env.step(np.zeros(1, np.float32))
    assert obs["state"].shape == (4,) and reward == 1.0


def test_a_stock_env_card_refuses_the_cells_bins_and_arms(tmp_path):
    from hil.budgets.card import load_card
    from hil.config import ConfigError

    gym_card = (Path(__file__).parent.parent / "budgets" / "cards" / "gym.toml").read_text()
    card = load_card(Path(__file__).parent.parent / "budgets" / "cards" / "gym.toml")
    assert card.env_id == "Pendulum-v1" and card.env_success == "return"
    bad = tmp_path / "card.toml"
    bad.write_text(gym_card.replace("[arms]\nrun = []", '[arms]\nrun = ["calibration"]'))
    with pytest.raises(ConfigError, match="arms"):
        load_card(bad)


@pytest.mark.slow
def test_a_stock_gymnasium_env_runs_through_hil_block_run(tmp_path):
    import json
    import os
    import subprocess
    import sys

    root = Path(__file__).parent.parent
    out = tmp_path / "block"
    r = subprocess.run([sys.executable, "-m", "hil.app.cli", "block", "run", str(root / "hil" / "configs" / "gym.toml"),
                        "--card", str(root / "budgets" / "cards" / "gym.toml"), "--out", str(out),
                        "--set", "block.total_env_steps=1500", "--set", "learner.warmup_transitions=500"],
                       capture_output=True, text=True, timeout=600, env={**os.environ, "PYTHONSAFEPATH": "1"})
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["transitions"]["match"] and summary["transitions"]["received_deduplicated"] == 1500
    assert summary["evaluation"]["baseline"]["policy"] == "zero action"
    report = json.loads((out / "report" / "report.json").read_text())
    assert report["verdict"] in ("REVISE", "NO_RL")  # a stock env is never promoted
    assert report["stages"]["A"]["pass"]  # the env's rewards and masks reach replay unchanged
    assert "not applicable to Pendulum-v1" in r.stdout
