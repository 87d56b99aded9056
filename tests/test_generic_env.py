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


# Envs a user brings in their own module, the way LeRobot's HIL-SERL envs come: gym imports
# `hiltest_envs` from the env id in every process of a block.
TESTS = Path(__file__).parent
BYO_ENV = {**__import__("os").environ, "PYTHONSAFEPATH": "1", "PYTHONPATH": str(TESTS)}


def test_a_dict_observation_keeps_its_images_as_frames_and_flattens_the_rest():
    import hiltest_envs  # noqa: F401 - registers the envs
    from hil.actors.generic import GenericEnvAdapter
    from hil.env_spaces import split_observation_space

    env = GenericEnvAdapter(gym.make("hiltest/ReachDict-v0", image_obs=True), "succeed")
    assert env.image_names == ("pixels/front",)
    assert env.observation_space["state"].shape == (3,)  # agent_pos (2) + clock (1): no pixel in the state
    obs, _ = env.reset(seed=3)
    assert obs["pixels/front"].shape == (32, 32, 3) and obs["pixels/front"].dtype == np.uint8
    assert obs["pixels/front"].max() == 255  # the agent's dot, as the env drew it
    np.testing.assert_array_equal(obs["state"][:2], env.unwrapped.x.astype(np.float32))
    channels_first = gym.spaces.Dict({"cam": gym.spaces.Box(0, 255, (3, 16, 24), np.uint8),
                                      "tiny": gym.spaces.Box(0, 255, (4,), np.uint8)})
    split = split_observation_space(channels_first)
    assert split.image_names == ("cam",) and split.state_dim == 4  # 4 bytes are a vector, not a picture
    frame = split.split({"cam": np.zeros((3, 16, 24), np.uint8), "tiny": np.arange(4, dtype=np.uint8)})
    assert frame["cam"].shape == (16, 24, 3) and frame["state"].tolist() == [0, 1, 2, 3]


def test_env_kwargs_reach_gym_make_and_success_comes_from_the_named_info_key():
    from hil.actors.build import dims, make_env

    base = ["actor.env_id=hiltest_envs:hiltest/ReachDict-v0", "actor.success_from=succeed"]
    cfg = load_config(overrides=[*base, "actor.env_kwargs.reward_type=sparse", "actor.env_kwargs.radius=5.0"])
    assert cfg.actor.env_kwargs == {"reward_type": "sparse", "radius": 5.0} and dims(cfg) == (3, 2)
    env = make_env(cfg)
    env.reset(seed=0)
    _, reward, terminated, _, info = env.step(np.zeros(2, np.float32))
    assert reward == 1.0 and terminated and info["record"].verdict.success  # radius 5: any start succeeds
    with pytest.raises(ValueError, match="gym.make raised TypeError.*the env failed, not hil"):
        make_env(load_config(overrides=[*base, "actor.env_kwargs.no_such_kwarg=1"]))
    typo = make_env(load_config(overrides=[base[0], "actor.success_from=suceed"]))
    typo.reset(seed=0)
    for _ in range(20):
        typo.step(np.zeros(2, np.float32))
    with pytest.raises(ValueError, match=r"set no info\['suceed'\] in a whole episode \(its info keys: succeed"):
        typo.reset(seed=1)  # never silently judged a failure for ever
    from hil.config import ConfigError

    with pytest.raises(ConfigError, match="env_kwargs are for a stock env"):
        load_config(overrides=["actor.env_kwargs.image_obs=true"])


def _byo_card(tmp_path: Path, env_id: str) -> Path:
    from conftest import demo_signed

    text = (TESTS.parent / "budgets" / "cards" / "gym.toml").read_text()
    text = text[:text.index("[[signatures]]")]
    card = tmp_path / "card.toml"
    card.write_text(text.replace('env_id = "Pendulum-v1"', f'env_id = "{env_id}"')
                    .replace('env_success = "return"', 'env_success = "succeed"')
                    .replace('failure_slice = "pendulum"', 'failure_slice = "reach"')
                    .replace("eval_episodes = 20", "eval_episodes = 10"))
    return demo_signed(card)


def _byo_config(tmp_path: Path, env_id: str) -> Path:
    config = tmp_path / "config.toml"
    config.write_text((TESTS.parent / "hil" / "configs" / "gym.toml").read_text()
                      .replace('env_id = "Pendulum-v1"', f'env_id = "{env_id}"\nsuccess_from = "succeed"\n'
                               'env_kwargs = { image_obs = true, reward_type = "dense" }')
                      .replace("random_steps = 1000", "random_steps = 300")
                      .replace("warmup_transitions = 1000", "warmup_transitions = 200")
                      .replace("eval_episodes = 20", "eval_episodes = 10"))
    return config


@pytest.mark.slow  # two real `hil block run`s, ~20 s
def test_an_env_that_fails_stops_the_block_in_one_line_at_its_first_step_or_in_an_actor(tmp_path):
    import subprocess
    import sys

    env_id = "hiltest_envs:hiltest/BrokenStep-v0"
    out = tmp_path / "block"
    r = subprocess.run([sys.executable, "-m", "hil.app.cli", "block", "run", str(_byo_config(tmp_path, env_id)),
                        "--card", str(_byo_card(tmp_path, env_id)), "--out", str(out)],
                       capture_output=True, text=True, timeout=300, env=BYO_ENV)
    lines = r.stderr.strip().splitlines()
    assert r.returncode != 0 and len(lines) == 1, r.stderr[-3000:]
    assert env_id in lines[0] and "AttributeError" in lines[0] and "no attribute 'qM'" in lines[0]
    assert "the env failed, not hil" in lines[0] and "Traceback" not in r.stdout + r.stderr
    env_id = "hiltest_envs:hiltest/BrokenOnMove-v0"  # the baseline passes; the actor fails once it explores
    out = tmp_path / "moved"
    r = subprocess.run([sys.executable, "-m", "hil.app.cli", "block", "run", str(_byo_config(tmp_path, env_id)),
                        "--card", str(_byo_card(tmp_path, env_id)), "--out", str(out)],
                       capture_output=True, text=True, timeout=300, env=BYO_ENV)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 1 and len(lines) == 1, r.stdout[-2000:] + r.stderr[-3000:]
    assert lines[0].startswith("hil block run: a0 stopped: env 'hiltest_envs:hiltest/BrokenOnMove-v0' raised "
                               "RuntimeError in its step 1: the contact solver diverged (the env failed, not hil)")
    assert not (out / "restarts.jsonl").exists()  # no restart: it would fail alike


@pytest.mark.slow
def test_a_dict_observation_env_with_an_info_success_key_runs_through_hil_block_run(tmp_path):
    import json
    import subprocess
    import sys

    from mcap.reader import make_reader

    env_id = "hiltest_envs:hiltest/ReachDict-v0"
    out = tmp_path / "block"
    r = subprocess.run([sys.executable, "-m", "hil.app.cli", "block", "run", str(_byo_config(tmp_path, env_id)),
                        "--card", str(_byo_card(tmp_path, env_id)), "--out", str(out),
                        "--set", "block.total_env_steps=600"],
                       capture_output=True, text=True, timeout=600, env=BYO_ENV)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["transitions"]["match"] and summary["transitions"]["received_deduplicated"] == 600
    report = json.loads((out / "report" / "report.json").read_text())
    assert report["env"] == {"id": env_id, "kwargs": {"image_obs": True, "reward_type": "dense"},
                             "success": "info['succeed']"}
    assert "Env: " + env_id + " (image_obs=True, reward_type='dense'); success: info['succeed']" in (
        out / "report" / "report.md").read_text()
    assert report["success"]["reach"]["baseline"]["successes"] == 0  # the zero action never reaches the origin
    files = sorted((out / "actors").rglob("*.mcap"))
    steps = [s for f in files for s in read_episode(f)[0]]
    assert {len(s["obs"]) for s in steps} == {3}  # the state alone: 32×32×3 pixels are not flattened into it
    judged = [s for f in sorted((out / "eval" / "candidate").rglob("*.mcap")) for s in read_episode(f)[0]]
    succeeded = [s for s in judged if s["success"]]
    assert len(succeeded) == report["success"]["reach"]["candidate"]["successes"] > 0  # the learner reaches it
    assert all(s["terminated"] for s in succeeded)  # info["succeed"] (which ends the env's episode) was read
    reader = make_reader(open(files[0], "rb"))
    frames = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/hil/camera"])]
    # one frame a step (record_frames_every = 1) and the reset's, which the first step acted on
    assert len(frames) == len(read_episode(files[0])[0]) + 1
    assert {f["frame_id"] for f in frames} == {"pixels/front"} and {(f["width"], f["height"]) for f in frames} == {(32, 32)}
