"""Vision blocks: cached image features against the uncached encoder, DrQ at sampling time
only, the encoder's hash on checkpoints and batches, the sparse reward's spec, the frame
monitor, and a vision block through `hil block run` over real processes."""

import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from hil.config import ConfigError, load_config
from hil.vision import (FrameEncoder, ImageFeatures, VisionError, load_encoder, proprio_dim, save_encoder,
                        select_views, view_offsets)

VISION = Path(__file__).resolve().parents[1] / "hil" / "configs" / "vision.toml"


@pytest.fixture
def encoder_file(tmp_path):
    torch.manual_seed(3)
    path = tmp_path / "enc.safetensors"
    save_encoder(path, FrameEncoder(width=8, keypoints=4), {"objective": "test: random weights"})
    return path


def _vision_cfg(encoder_file, *overrides):
    """hil/configs/vision.toml with a test encoder in place of the shipped one (whose hash it pins)."""
    return load_config(VISION, [f"vision.encoder={encoder_file}", 'vision.encoder_sha256=""', *overrides])


def _shift_by_hand(img: np.ndarray, dy: int, dx: int) -> np.ndarray:
    """(H, W, 3) moved by (dy, dx) with the edge pixels repeated: DrQ's pad-and-crop, in numpy."""
    h, w, _ = img.shape
    p = max(abs(dy), abs(dx))
    padded = np.pad(img, ((p, p), (p, p), (0, 0)), mode="edge")
    return padded[p + dy:p + dy + h, p + dx:p + dx + w]


def test_cached_views_equal_the_encoder_run_on_each_shifted_frame(encoder_file):
    enc = load_encoder(encoder_file)
    feats = ImageFeatures(enc, ("front", "wrist"), 64, views=5, shift_px=4)
    rng = np.random.default_rng(0)
    frames = {c: rng.integers(1, 255, (64, 64, 3), dtype=np.uint8) for c in ("front", "wrist")}
    cached = feats.views(frames).reshape(5, 2, enc.net.features)
    for v, (dy, dx) in enumerate(view_offsets(5, 4)):
        for c, cam in enumerate(("front", "wrist")):
            x = torch.from_numpy(_shift_by_hand(frames[cam], dy, dx).copy()).permute(2, 0, 1)[None].float() / 255
            with torch.no_grad():
                direct = enc.net(x)[0].numpy()
            np.testing.assert_allclose(cached[v, c], direct, atol=1e-5)
    assert not np.allclose(cached[0], cached[1])  # a shifted view is another input
    # a black, missing or wrong-shaped frame gives zeros and is counted, never an exception
    assert not feats.views({**frames, "wrist": np.zeros((64, 64, 3), np.uint8)}).any()
    assert not feats.views({"front": frames["front"]}).any()
    assert not feats.views({**frames, "front": frames["front"][:32]}).any()
    assert feats.bad_frames == 3


def test_the_actor_sends_features_the_learner_recomputes_from_the_recorded_frames(encoder_file, tmp_path):
    """The actor's transitions (features of every view, cached per step) against the learner's
    path for demos: the same frames read back from MCAP and run through the encoder again."""
    from hil.actors.build import make_components
    from hil.actors.hooks import ActorHook
    from hil.actors.loop import ActorLoop, NextFeatures
    from hil.actors.recording import Recorder
    from hil.learner.demos import load_demo_transitions

    cfg = _vision_cfg(encoder_file, "actor.record_frames_every=1", "cell.slice=nominal")
    env, safety, base, slot = make_components(cfg)
    sent = []

    class Tap(ActorHook):
        RANK = {"after": 50}

        def after(self, step):
            sent.append((step.pobs, step.next_pobs))
            return step

    loop = ActorLoop("a0", env, cfg.actor, safety, base, slot, seed=0, deterministic=True)
    loop.attach([NextFeatures(loop), Tap(), Recorder("a0", tmp_path, loop.events, 1)])
    try:
        loop.run_episode(1, 11, max_steps=25)
    finally:
        env.close()
    obs = np.stack([o for o, _ in sent])
    head = proprio_dim() + 8  # proprio, base action, phase one-hot
    assert obs.shape == (len(sent), head + 5 * slot.vision.view_dim) and slot.obs_dim == head + slot.vision.view_dim
    rows = load_demo_transitions(sorted(tmp_path.glob("*.mcap")), "residual", cfg.actor.residual_alpha,
                                 vision=slot.vision)
    np.testing.assert_allclose(rows["obs"], obs, atol=1e-5)
    np.testing.assert_allclose(rows["next_obs"][:-1], np.stack([n for _, n in sent])[:-1], atol=1e-5)
    # the head is the recorded state's proprioception and wrench; the fixture estimate is nowhere in it
    from hil.cell.layout import FIXTURE_ESTIMATE
    from hil.records import read_episode

    recorded = np.array([s["obs"] for s in read_episode(sorted(tmp_path.glob("*.mcap"))[0])[0]], np.float32)
    np.testing.assert_allclose(obs[:, :proprio_dim()], recorded[:, :proprio_dim()], atol=1e-6)
    estimate = recorded[0, FIXTURE_ESTIMATE]
    assert not np.isclose(obs[0][:, None], estimate[None, :], atol=1e-7).any()


def test_drq_views_are_drawn_at_sampling_time_and_the_stored_rows_never_change():
    from hil.learner.replay import ReplayStore
    from hil.messages import TransitionBatch

    head, view, views, n = 3, 2, 5, 40
    rows = np.zeros((n, head + view * views), np.float32)
    rows[:, :head] = np.arange(n)[:, None]
    for v in range(views):
        rows[:, head + v * view:head + (v + 1) * view] = 100 * v + np.arange(n)[:, None]  # view v of row i: 100v + i
    store = ReplayStore(rows.shape[1], 4, 1000, views=(head, view, views))
    z = np.zeros(n, np.uint8)
    store.ingest(TransitionBatch("a0", 1, 0, rows, rows + 0.5, np.zeros((n, 4), np.float32), np.zeros(n, np.float32),
                                 z, z, z, z, np.zeros(n, np.int64), np.arange(n, dtype=np.int64)))
    before = store.online.data["obs"][:n].copy()
    rng = np.random.default_rng(0)
    drawn_obs, drawn_next = [], []
    for _ in range(20):
        b = store.sample(64, 0.0, rng)
        obs, nxt = b["obs"].numpy(), b["next_obs"].numpy()
        assert obs.shape == (64, head + view)
        i = obs[:, 0].astype(int)  # which row each sample is
        v_obs = np.round((obs[:, head] - i) / 100).astype(int)
        v_next = np.round((nxt[:, head] - 0.5 - i) / 100).astype(int)
        np.testing.assert_array_equal(obs[:, head:], rows[i][:, head:].reshape(64, views, view)[np.arange(64), v_obs])
        drawn_obs += v_obs.tolist()
        drawn_next += v_next.tolist()
    assert set(drawn_obs) == set(range(views)) == set(drawn_next)
    assert np.mean(np.array(drawn_obs) == np.array(drawn_next)) < 0.5  # obs and next_obs drawn on their own
    np.testing.assert_array_equal(store.online.data["obs"][:n], before)  # augmentation never touches replay
    # the actor acts on view 0, the unshifted one: the prefix of the wire row
    np.testing.assert_array_equal(select_views(rows, head, view, views, np.zeros(n, int)), rows[:, :head + view])


def test_a_checkpoint_or_batch_of_another_encoder_is_refused(encoder_file, tmp_path):
    from hil.actors.build import make_components
    from hil.learner.service import LearnerService
    from hil.messages import CheckpointMessage, TransitionBatch
    from hil.policy import PolicyNet, save_policy
    from hil.transport import Bus

    cfg = _vision_cfg(encoder_file)
    env, _, _, slot = make_components(cfg)
    env.close()
    mine = slot.encoder_sha256
    net = PolicyNet(slot.obs_dim, 4)
    for version, sha in ((1, "0" * 64), (2, ""), (3, mine)):
        net.encoder_sha256 = sha
        slot.inbox.put(("hil/x/checkpoints", CheckpointMessage(version, net.architecture(), net.weights()).to_bytes()))
        swapped = slot.swap_if_newer()
        assert swapped == (sha == mine) and slot.version == (3 if sha == mine else 0)
    assert slot.rejections.counts["encoder"] == 2
    # a policy file of another encoder is refused when an evaluation loads it
    net.encoder_sha256 = "f" * 64
    save_policy(tmp_path / "p.safetensors", net, 1, {})
    with pytest.raises(ValueError, match="image encoder ffffffffffff"):
        make_components(cfg, policy_file=str(tmp_path / "p.safetensors"))
    # the learner refuses a batch whose features came from another encoder
    feats = slot.vision
    head = proprio_dim() + 8
    bus = Bus()
    service = LearnerService(cfg, tmp_path / "learner", bus.transport(), head + feats.view_dim, 4,
                             vision=(head, feats.view_dim, feats.n_views, mine))
    n, wide = 3, head + feats.dim
    z = np.zeros((n, wide), np.float32)
    for enc in ("e-other", mine):
        batch = TransitionBatch("a9", 1 if enc != mine else 2, 0, z, z, np.zeros((n, 4), np.float32),
                                np.zeros(n, np.float32), *[np.zeros(n, np.uint8)] * 4, np.ones(n, np.int64),
                                np.arange(n, dtype=np.int64) + (10 if enc == mine else 0),
                                reward_version=service.reward_version, encoder=enc)
        bus.transport().publish(service.keys.transitions("a9"), batch.to_bytes())
    assert service.drain() == n and service.rejections.counts["encoder"] == 1
    assert service.agent.published_policy.architecture()["encoder_sha256"] == mine
    # and the encoder file itself: another hash, a missing file, not an encoder
    with pytest.raises(VisionError, match="is not the config's"):
        load_encoder(encoder_file, "1" * 64)
    with pytest.raises(VisionError, match="no such file"):
        load_encoder(tmp_path / "absent.safetensors")
    (tmp_path / "bad.safetensors").write_bytes(b"not safetensors")
    with pytest.raises(VisionError, match="not a hil frame encoder"):
        load_encoder(tmp_path / "bad.safetensors")


def test_vision_config_needs_square_cameras_and_the_cell():
    with pytest.raises(ConfigError, match="square cameras"):
        load_config(VISION, ['cell.cameras.names=[]'])
    with pytest.raises(ConfigError, match="views must be 1, 5 or 9"):
        load_config(VISION, ["vision.views=4"])
    with pytest.raises(ConfigError, match="reward.sparse"):
        load_config(VISION, ["reward.sparse=true"])


def test_the_sparse_reward_is_the_classifiers_decision_alone(tmp_path):
    from hil.actors.hooks import Events
    from hil.actors.rewarding import ClassifierHook
    from hil.rewards.runtime import PRIVILEGED_TERMS, reward_description, reward_spec, reward_version

    clf = tmp_path / "clf.safetensors"
    clf.write_bytes(b"weights")
    clf.with_suffix(".card.json").write_text(json.dumps({"threshold": 0.7}))
    shaped = load_config(VISION, [f"reward.classifier={clf}"])
    sparse = replace(shaped, reward=replace(shaped.reward, sparse=True))
    spec = reward_spec(sparse)
    assert spec["source"] == "classifier_sparse" and spec["terms"] == {}
    assert not any(t in json.dumps(spec) for t in PRIVILEGED_TERMS)  # no term that reads the true hole pose
    assert all(t in reward_spec(shaped)["terms"] for t in PRIVILEGED_TERMS)
    assert reward_version(sparse) != reward_version(shaped)
    assert reward_description(sparse).startswith("sparse")

    class Model:  # the classifier's runtime seam: a probability and its decision
        monitor = type("M", (), {"disagreements": 0, "total": 0})()

        def __init__(self, prob):
            self.prob = prob

        def probability(self, frames, state=None):
            return self.prob

        def observe(self, *a):
            return self.prob >= 0.7

        def drain_events(self):
            return []

    import dataclasses

    @dataclasses.dataclass(frozen=True)
    class S:  # what the hook reads of a step; 7.25 stands for the shaped terms' total
        reward: float
        classifier_prob: float = -1.0
        frames: dict = dataclasses.field(default_factory=dict)
        obs: dict = dataclasses.field(default_factory=dict)
        episode: int = 1
        t: int = 3
        success: bool = False
        cell_time_s: float = 0.3
        record: object = type("R", (), {"reward_terms": type("T", (), {"success": 0.0})()})()
        terminated: bool = False
        truncated: bool = False
        quota_hit: bool = False
        learner_terminal: bool = False
        after_learner_end: bool = False

    for prob, want in ((0.9, 1.0), (0.2, 0.0)):
        out = ClassifierHook(Model(prob), 5.0, Events("a0"), sparse=True).after(S(reward=7.25))
        assert out.reward == want and out.learner_terminal == (want == 1.0) and not out.after_learner_end
    assert ClassifierHook(Model(0.9), 5.0, Events("a0")).after(S(reward=7.25)).reward == 7.25 + 5.0
    # HIL-SERL's episode: the first success pays 1 and ends the learner's episode; the cell's later
    # steps pay nothing and are not the learner's, however long the classifier keeps saying yes
    hook = ClassifierHook(Model(0.2), 5.0, Events("a0"), sparse=True)
    steps = []
    for episode, probs in ((1, (0.2, 0.9, 0.95, 0.95, 0.95)), (2, (0.9,))):
        for t, prob in enumerate(probs):
            hook.model.prob = prob
            steps.append(hook.after(S(reward=7.25, episode=episode, t=t + 1)))
    assert [x.reward for x in steps] == [0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    assert [x.learner_terminal for x in steps] == [False, True, False, False, False, True]
    assert [x.after_learner_end for x in steps] == [False, False, True, True, True, False]
    assert hook.counters()["classifier_ended_early"] == 2


def test_the_frame_monitor_catches_frozen_and_wrong_shaped_frames(make_env):
    from hil.cell.protocol import cell_of
    from hil.config import ResetConfig
    from hil.resets.faults import FaultInjector

    from hil.cell_config import CameraConfig

    env = make_env(cameras=CameraConfig(names=("front", "wrist")))
    cell = cell_of(env)
    for fault, expect in (("frozen", "frozen frames"), ("shape", "is not (64, 64, 3)"), (None, None)):
        inj = FaultInjector(ResetConfig(), np.random.default_rng(0), (64, 64, 3))
        obs, _ = env.reset(seed=5)
        inj.begin(1, cell)
        first = {k: v for k, v in obs.items() if k != "state"}
        for t in range(1, 12):
            obs, *_ = env.step(np.array([0.5, 0.0, -0.5, 0.0], np.float32))
            if fault == "frozen":
                obs = {**obs, **{k: v.copy() for k, v in first.items()}}
            elif fault == "shape" and t == 6:
                obs = {**obs, "wrist": obs["wrist"][:48]}
            inj.after_step(t, cell, obs)
        if expect is None:
            assert inj.detected is None
        else:
            assert inj.detected == "camera_fault" and expect in inj.reason, inj.reason
    env.close()


def test_each_camera_has_its_own_learned_head_in_the_actor_and_in_every_critic_member(tmp_path):
    import torch

    from hil.camera_heads import CameraHeads, CameraLayout
    from hil.learner.rlpd import RLPDAgent
    from hil.learner.service import camera_layout_of
    from hil.policy import load_policy, save_policy

    cfg = load_config(VISION, ["learner.compile=false", "learner.batch_size=32"])
    layout = camera_layout_of(cfg, (26, 64, 5, "sha"))
    assert layout == CameraLayout(26, 2, 32, 32)
    assert camera_layout_of(load_config(VISION, ["vision.camera_head=0"]), (26, 64, 5, "sha")) is None
    # a camera's head reads that camera's features only, and the non-image head passes untouched
    heads = CameraHeads(layout)
    x = torch.randn(8, 90)
    y = heads(x)
    moved = x.clone()
    moved[:, 26 + 32:] += 1.0  # the wrist camera's features
    y2 = heads(moved)
    assert y.shape == (8, 26 + 64) and torch.equal(y[:, :26], x[:, :26])
    assert torch.equal(y2[:, :26 + 32], y[:, :26 + 32]) and not torch.allclose(y2[:, 26 + 32:], y[:, 26 + 32:])
    assert y[:, 26:].abs().max() <= 1.0  # tanh
    agent = RLPDAgent(90, 4, cfg.learner, seed=0, camera_layout=layout)
    assert agent.critic.camera_heads.camera_weight(1).shape == (cfg.learner.ensemble, 32, 32)
    # a member subset reads its members' own heads: the same Q as the whole ensemble's rows
    obs_n, a = torch.randn(16, 90), torch.rand(16, 4) * 2 - 1
    members = torch.tensor([2, 0])
    with torch.no_grad():
        assert torch.allclose(agent.critic(obs_n, a, members), agent.critic(obs_n, a)[members], atol=1e-6)
    g = torch.Generator().manual_seed(0)
    batch = {"obs": torch.randn(32, 90, generator=g), "action": torch.rand(32, 4, generator=g) * 2 - 1,
             "reward": torch.randn(32, generator=g), "next_obs": torch.randn(32, 90, generator=g),
             "terminated": torch.zeros(32)}
    before = (agent.actor.camera_heads.weight.detach().clone(), agent.critic.camera_heads.weight.detach().clone())
    for _ in range(cfg.learner.actor_warmup_updates // cfg.learner.utd + 2):
        agent.update(lambda: batch)
    assert not torch.equal(before[0], agent.actor.camera_heads.weight)  # both sets of heads learn
    assert not torch.equal(before[1], agent.critic.camera_heads.weight)
    for heads in (agent.actor.camera_heads, agent.critic.camera_heads):  # no camera reads another's features
        assert torch.count_nonzero(heads.weight * (1 - heads.mask)) == 0
    path = tmp_path / "p.safetensors"
    save_policy(path, agent.published_policy, 1, {})
    net = load_policy(path)[0]
    o = np.random.default_rng(0).normal(size=90).astype(np.float32)
    np.testing.assert_array_equal(net.act(o), agent.published_policy.act(o))


@pytest.mark.slow
def test_a_vision_block_runs_end_to_end_with_its_encoder_named_everywhere(tmp_path):
    from conftest import demo_signed
    from hil.budgets.card import DEFAULT_CARD

    card = tmp_path / "card.toml"
    card.write_text(DEFAULT_CARD.read_text().replace("eval_episodes = 200", "eval_episodes = 3")
                    .replace("supervised_episodes = 40", "supervised_episodes = 1")
                    .replace("competence_episodes = 50", "competence_episodes = 1")
                    .replace("regression_episodes = 60", "regression_episodes = 1")
                    .replace("shadow_episodes = 20", "shadow_episodes = 1")
                    .replace('run = ["residual-zero", "calibration", "tuning", "dataset", "offline"]',
                             'run = ["residual-zero"]'))
    demo_signed(card)
    out = tmp_path / "block"
    sets = ["learner.warmup_transitions=100", "learner.utd=1", "learner.batch_size=64", "learner.hidden=[64, 64]",
            "learner.checkpoint_every_updates=80", "learner.compile=false", "block.total_env_steps=500",
            "block.demo_episodes=2", "block.select_checkpoints=2", "block.select_episodes=1"]
    args = [sys.executable, "-m", "hil.app.cli", "block", "run", str(VISION), "--card", str(card), "--out", str(out)]
    r = subprocess.run([*args, *[x for s in sets for x in ("--set", s)]], capture_output=True, text=True,
                       timeout=900, env={**os.environ, "PYTHONSAFEPATH": "1"}, cwd=VISION.parents[2])
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    sha = load_encoder(VISION.parents[0] / "vision" / "encoder.safetensors").sha256
    frozen = load_config(out / "config.toml")
    assert frozen.vision.encoder_sha256 == sha and Path(frozen.vision.encoder).is_absolute()
    from hil.policy import load_policy

    cand = sorted((out / "learner" / "checkpoints").glob("policy-*.safetensors"))[-1]
    net = load_policy(cand)[0]
    assert net.encoder_sha256 == sha and net.obs_dim == proprio_dim() + 8 + 64
    # each camera's 32 features through the policy's own learned head (vision.camera_head = 32)
    assert net.architecture()["camera_heads"] == {"head": proprio_dim() + 8, "cameras": 2, "features": 32, "out": 32}
    report = json.loads((out / "report" / "report.json").read_text())
    assert report["observation"].startswith("images: front, wrist at 64 px") and sha[:12] in report["observation"]
    assert "Policy observations: images" in (out / "report" / "report.md").read_text()
    stage_c = json.loads((out / "shadow" / "tests.json").read_text())
    assert all(t["pass"] for t in stage_c.values()), stage_c
    summary = json.loads((out / "summary.json").read_text())
    assert summary["transitions"]["match"]
    # a missing encoder: one line, before the block starts
    r = subprocess.run([*args[:-1], str(tmp_path / "b2"), "--set", f"vision.encoder={tmp_path / 'none.safetensors'}"],
                       capture_output=True, text=True, timeout=300, env={**os.environ, "PYTHONSAFEPATH": "1"},
                       cwd=VISION.parents[2])
    assert r.returncode != 0 and "no such file" in r.stderr + r.stdout
    assert not (tmp_path / "b2" / "baseline").exists()


def test_a_sparse_block_that_keeps_the_corrections_out_of_the_demo_buffer_is_told_so_once(tmp_path):
    from hil.app.stages import BlockState, freeze_config

    clf = tmp_path / "clf.safetensors"
    clf.write_bytes(b"weights")
    sets = [f"reward.classifier={clf}", "reward.sparse=true"]
    said = {}
    for routed in (False, True):
        lines: list[str] = []
        cfg = load_config(VISION, [*sets, f"learner.interventions_to_demo={str(routed).lower()}"])
        out = tmp_path / f"run-{routed}"
        out.mkdir()
        s = freeze_config(BlockState(cfg, out, tmp_path / "card.toml", echo=lines.append))
        assert s.frozen_config.is_file()
        said[routed] = [line for line in lines if "interventions_to_demo" in line]
    assert len(said[False]) == 1 and "demo buffer too" in said[False][0] and said[True] == []


def test_pooled_maps_sit_beside_the_keypoints_and_an_older_encoder_file_loads_without_them(tmp_path):
    from safetensors.torch import save as safetensors_save

    torch.manual_seed(5)
    plain = FrameEncoder(width=8, keypoints=4)
    pooled = FrameEncoder(width=8, keypoints=4, pooled=2)
    pooled.load_state_dict(plain.state_dict())  # the same weights: pooling adds no parameter
    assert (plain.features, pooled.features) == (8, 8 + 8 * 4)
    x = torch.rand(3, 3, 64, 64)
    with torch.no_grad():
        out, kp = pooled(x), plain(x)
        first = torch.relu(plain.net[0](x))  # (3, 8, 32, 32)
    np.testing.assert_allclose(out[:, :8].numpy(), kp.numpy(), atol=1e-6)
    by_hand = first.reshape(3, 8, 2, 16, 2, 16).mean(dim=(3, 5)).reshape(3, 32)  # 2×2 grid, channel-major
    np.testing.assert_allclose(out[:, 8:].numpy(), by_hand.numpy(), atol=1e-6)
    save_encoder(tmp_path / "p.safetensors", pooled, {"objective": "test"})
    again = load_encoder(tmp_path / "p.safetensors")
    assert again.net.pooled == 2 and again.net.features == 40
    older = {"kind": "hil_frame_encoder", "width": "8", "keypoints": "4", "manifest": "{}"}  # before `pooled`
    (tmp_path / "old.safetensors").write_bytes(safetensors_save(plain.state_dict(), metadata=older))
    assert load_encoder(tmp_path / "old.safetensors").net.features == 8
    with pytest.raises(ValueError, match="pooled"):
        FrameEncoder(width=8, keypoints=4, pooled=5)


def test_pretraining_writes_a_frozen_encoder_whose_pooled_maps_are_a_read_out_of_the_keypoints_training(tmp_path):
    from hil.learner.encoder import PretrainConfig, pretrain_encoder
    from hil.rewards.frames import collect_frames

    cfg = load_config()
    data = collect_frames(cfg, ("nominal",), 2, seed=1, every=8)
    runs = {}
    for g in (0, 2):
        out = tmp_path / f"enc-{g}.safetensors"
        net, manifest = pretrain_encoder(data, out, PretrainConfig(epochs=1, width=8, keypoints=4, pooled=g))
        runs[g] = (load_encoder(out), manifest)
    (plain, m0), (pooled, m2) = runs[0], runs[2]
    assert m2["features_per_camera"] == 8 + 8 * 4 and m2["config"]["pooled"] == 2
    # the decoder reads the keypoints only, so the same seed trains the same weights either way
    for (k, a), b in zip(plain.net.state_dict().items(), pooled.net.state_dict().values()):
        assert torch.equal(a, b), k
    assert m0["metrics"]["held_out_reconstruction_mse"] == m2["metrics"]["held_out_reconstruction_mse"]
    assert plain.sha256 != pooled.sha256  # another feature function: another file, another hash
    assert not any(p.requires_grad for p in pooled.net.parameters())


def test_a_sparse_blocks_report_says_how_often_the_classifier_ended_the_learners_episode(tmp_path):
    from hil.budgets.report import _inputs_record

    clf = tmp_path / "clf.safetensors"
    clf.write_bytes(b"weights")
    clf.with_suffix(".card.json").write_text(json.dumps({"threshold": 0.7}))
    cfg = load_config(VISION, [f"reward.classifier={clf}", "reward.sparse=true"])
    counts = {"ended_by_classifier": 146, "ended_by_classifier_on_failure": 1}  # the summary's reward record
    line = _inputs_record(cfg, counts)["reward"]
    assert line.startswith("sparse") and "ended 146 learner episodes" in line and "1 of them" in line
    shaped = load_config(VISION, [f"reward.classifier={clf}"])
    assert "ended" not in _inputs_record(shaped, counts)["reward"]  # only a sparse block's line
