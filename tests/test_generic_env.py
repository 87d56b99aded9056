"""An actor on a Gymnasium env other than the cell: env reward, info["is_success"], the same learner."""


import gymnasium as gym
import numpy as np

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
