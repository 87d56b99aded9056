"""The ACT-style baseline: chunk execution, the stale-chunk rule, approval by hash, residual-zero
over the checkpoint, and the horizon diagnosis, on real MuJoCo episodes and real MCAP files."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from hil.chunking import ChunkExecution, ChunkExecutor, ensemble_weights, load_chunk_policy, save_chunk_policy
from hil.config import ConfigError, load_config

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "budgets" / "cards" / "act"
CHECKPOINT = SHIPPED / "act-nominal.safetensors"


class _CountingNet:
    """A chunk 'policy' whose chunk planned at step t is [10 t + j for j < K] (one action dim)."""

    act_dim, chunk = 1, 3

    def __init__(self) -> None:
        self.t = 0

    def predict(self, obs):
        out = np.array([[10.0 * self.t + j] for j in range(self.chunk)], np.float32)
        self.t += 1
        return out


def test_temporal_ensembling_matches_a_hand_computed_example():
    ex = ChunkExecutor(_CountingNet(), ChunkExecution(3, 1, ensemble=True, ensemble_m=0.5), deadline_s=1.0)
    steps = [ex.step(np.zeros(1)) for _ in range(4)]
    # t = 2: chunks planned at 0, 1, 2 give entries 2, 11, 20, weighted 1, e^-0.5, e^-1 (oldest first)
    w = np.exp(-0.5 * np.arange(3))
    assert steps[2].action[0] == pytest.approx((2 * w[0] + 11 * w[1] + 20 * w[2]) / w.sum(), rel=1e-6)
    assert steps[2].age_steps == 2  # the oldest chunk acting was planned two steps ago
    # t = 3: the chunk of step 0 has run out; entries 12, 21, 30
    assert steps[3].action[0] == pytest.approx((12 * w[0] + 21 * w[1] + 30 * w[2]) / w.sum(), rel=1e-6)
    assert steps[0].action[0] == 0.0 and steps[0].age_steps == 0
    assert ensemble_weights(3, 0.5).sum() == pytest.approx(1.0)


def test_a_fixed_horizon_replays_the_newest_chunk_then_replans():
    ex = ChunkExecutor(_CountingNet(), ChunkExecution(3, 2, ensemble=False), deadline_s=1.0)
    got = [(float(s.action[0]), s.age_steps, s.latency_s > 0) for s in (ex.step(np.zeros(1)) for _ in range(5))]
    assert [a for a, _, _ in got] == [0.0, 1.0, 10.0, 11.0, 20.0]
    assert [age for _, age, _ in got] == [0, 1, 0, 1, 0]
    assert [replanned for _, _, replanned in got] == [True, False, True, False, True]


def test_a_late_chunk_is_rejected_and_the_executor_asks_again():
    now = [0.0]

    class Slow(_CountingNet):
        def predict(self, obs):
            now[0] += 0.2 if self.t == 1 else 0.001  # the second inference takes 200 ms
            return super().predict(obs)

    ex = ChunkExecutor(Slow(), ChunkExecution(3, 1, ensemble=False), deadline_s=0.05, clock=lambda: now[0])
    s0, s1, s2 = (ex.step(np.zeros(1)) for _ in range(3))
    assert not s0.rejected and s1.rejected and not s2.rejected
    assert s1.action[0] == 0.0 and s1.latency_s == pytest.approx(0.2)
    assert s2.action[0] == 20.0 and ex.rejected == 1  # nothing of the late chunk was kept


@pytest.mark.parametrize("layers, heads, memory, symlog", [(2, 4, 4, 3.0), (1, 2, 3, 0.0), (3, 8, 2, 1.0)])
def test_the_executors_compiled_and_numpy_forwards_equal_the_torch_module(layers, heads, memory, symlog):
    import torch

    from hil.chunking import ChunkPolicyNet

    torch.manual_seed(layers)
    net = ChunkPolicyNet(25, 4, 5, d_model=32, layers=layers, heads=heads, memory_tokens=memory, symlog=symlog)
    with torch.no_grad():  # non-trivial norms and normalization, so folding them in is exercised
        for name, p in net.named_parameters():
            if "norm" in name:
                p.add_(0.3 * torch.randn_like(p))
    rng = np.random.default_rng(0)
    net.set_normalization(rng.normal(size=25), rng.uniform(0.1, 2.0, size=25))
    obs = rng.normal(size=(64, 25)).astype(np.float32) * 3.0
    with torch.no_grad():
        want = net.eval()(torch.from_numpy(obs)).numpy()
    got = np.stack([net.predict(o) for o in obs])
    assert got.dtype == np.float32 and got.shape == (64, 5, 4)
    np.testing.assert_allclose(got, want, atol=2e-5)
    from hil.chunk_inference import ChunkInference

    both = ChunkInference(net), ChunkInference(net, native=False)
    assert both[1].backend == "numpy"
    for inference in both:  # the compiled kernel (where a C compiler is: CI has one) and numpy alike
        np.testing.assert_allclose(np.stack([inference(o) for o in obs]), want, atol=2e-5)
    with torch.no_grad():  # new weights: the next predict reads them, not a stale snapshot
        net.head.bias.add_(0.5)
    net.train(False)
    with torch.no_grad():
        moved = net(torch.from_numpy(obs[:1])).numpy()[0]
    np.testing.assert_allclose(net.predict(obs[0]), moved, atol=2e-5)
    assert np.abs(moved - want[0]).max() > 0.01


@pytest.mark.parametrize("chunk, horizon", [(0, 1), (5, 0), (3, 5)])
def test_bad_chunk_sizes_and_horizons_are_refused_at_load(chunk, horizon):
    from hil.learner.act import ACTConfig

    with pytest.raises(ValueError, match="chunk|horizon"):
        ChunkExecution(chunk, horizon)
    with pytest.raises(ValueError, match="chunk|horizon"):
        ACTConfig(chunk=chunk, horizon=horizon)
    with pytest.raises(ConfigError, match="chunk_horizon"):
        load_config(overrides=["actor.chunk_horizon=-1"])


def test_bc_train_act_cli_writes_a_manifest_and_refuses_a_horizon_longer_than_the_chunk(tmp_path):
    out = tmp_path / "act.safetensors"
    args = [sys.executable, "-m", "hil.app.cli", "bc", "train", "--policy", "act", "--demos", str(SHIPPED / "demos"), "--out", str(out)]
    bad = subprocess.run([*args, "--chunk", "3", "--horizon", "4"], capture_output=True, text=True, cwd=REPO)
    assert bad.returncode != 0 and "longer than the chunk" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    ok = subprocess.run([*args, "--epochs", "2"], capture_output=True, text=True, cwd=REPO)
    assert ok.returncode == 0, ok.stderr[-2000:]
    _, manifest = load_chunk_policy(out)
    assert manifest["chunk"] == 5 and manifest["execution"]["horizon"] == 1 and manifest["data_hash"]
    assert set(manifest["metrics"]) >= {"train_l1", "val_l1", "train_seconds"} and manifest["obs_layout"]
    assert (out.parent / manifest["demos"]).resolve() == (SHIPPED / "demos").resolve()
    assert re.search(r"sha256 [0-9a-f]{64}", ok.stdout)


def _run_folder(cfg, policy, folder, episodes=3, run_cfg=None):
    from hil.actors.evaluate import evaluate
    from hil.records import STEP_TOPIC, read_topics

    evaluate(cfg, policy, "tight-offset", episodes, out_dir=folder, run_cfg=run_cfg)
    # None for an episode where Π_C held a late action (the host's timing, not the policy)
    return [None if any("rejected_stale" in s["projection_flags"] for s in steps) else
            [(s["sent"], s["next_obs"], s["success"]) for s in steps]
            for steps in (read_topics(f)[STEP_TOPIC] for f in sorted(folder.glob("ep-*.mcap")))]


def test_residual_zero_over_the_act_checkpoint_reproduces_it_step_for_step(tmp_path):
    cfg = load_config()
    act = _run_folder(cfg, str(CHECKPOINT), tmp_path / "act")
    zero_cfg = replace(cfg, actor=replace(cfg.actor, mode="residual", residual_base="act", base_checkpoint=str(CHECKPOINT)))
    zero = _run_folder(cfg, "", tmp_path / "zero", run_cfg=zero_cfg)
    pairs = [(a, z) for a, z in zip(act, zero) if a is not None and z is not None]
    assert len(act) == len(zero) == 3 and len(pairs) >= 2 and all(a == z for a, z in pairs)
    skill = _run_folder(cfg, "", tmp_path / "skill")
    assert any(s != a for s, a in zip(skill, act) if s and a)  # the checkpoint is not the skill: this can fail


def test_a_chunk_slower_than_the_deadline_is_held_by_the_projection_and_logged_in_mcap(tmp_path):
    from hil.actors.build import make_components
    from hil.actors.evaluate import config_for_policy, recording_loop
    from hil.policy import one_torch_thread
    from hil.records import read_episode

    cfg = config_for_policy(load_config(), str(CHECKPOINT))
    env, safety, base, slot = make_components(cfg, "nominal")
    real, calls = base.chunks.clock, [0]

    def clock():  # the 6th inference (step 5) takes 1.5 deadlines
        calls[0] += 1
        return real() + (1.5 * cfg.cell.safety.deadline_s if calls[0] == 12 else 0.0)

    base.chunks.clock = clock
    loop = recording_loop("a0", env, cfg, safety, base, slot, tmp_path, seed=3)
    try:
        with one_torch_thread():
            loop.run_episode(1, 50_003)
    finally:
        env.close()
    steps, _ = read_episode(tmp_path / "ep-000001.mcap")
    deadline = cfg.cell.safety.deadline_s
    held = {s["step"]: s for s in steps if "rejected_stale" in s["projection_flags"]}
    assert 6 in held and not any(held[6]["sent"]) and held[6]["chunk_latency_s"] > deadline
    # On a busy host another step may miss the deadline for real: then its own age says so.
    assert all(s["chunk_latency_s"] > deadline or s["action_age_s"] > deadline for s in held.values())
    assert all(s["chunk_age_steps"] == 0 for s in steps if s["step"] not in held)  # re-planned every step
    assert base.chunks.rejected >= 1 and len(steps) > 6


def _card(tmp_path, baseline: Path, sha: str, slice_name="tight-offset", episodes=30):
    from conftest import demo_signed

    text = (REPO / "budgets" / "cards" / "act.toml").read_text()
    text = re.sub(r'^baseline = .*$', f'baseline = "{baseline}"', text, flags=re.M)
    text = re.sub(r'^baseline_sha256 = .*$', f'baseline_sha256 = "{sha}"', text, flags=re.M)
    text = re.sub(r'^failure_slice = .*$', f'failure_slice = "{slice_name}"', text, flags=re.M)
    text = re.sub(r'^eval_episodes = .*$', f'eval_episodes = {episodes}', text, flags=re.M)
    path = tmp_path / "card.toml"
    path.write_text(text)
    return demo_signed(path)


def _sha(path: Path) -> str:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_the_card_approves_the_checkpoint_by_hash_and_refuses_anything_else(tmp_path):
    from hil.budgets.approval import ApprovalError, approve_baseline
    from hil.budgets.card import load_card

    cfg = load_config()
    good = load_card(_card(tmp_path, CHECKPOINT, _sha(CHECKPOINT)))
    run_cfg, record = approve_baseline(good, cfg)
    assert run_cfg.actor.residual_base == "act" and run_cfg.actor.base_checkpoint == str(CHECKPOINT)
    assert Path(run_cfg.block.demos).resolve() == (SHIPPED / "demos").resolve()
    assert record["label"].startswith(f"approved checkpoint {CHECKPOINT} (sha256 {_sha(CHECKPOINT)[:16]}")

    def refused(card_baseline: Path, sha: str) -> str:
        with pytest.raises(ApprovalError) as exc:
            approve_baseline(replace(good, baseline=str(card_baseline), baseline_sha256=sha), cfg)
        assert "\n" not in str(exc.value)
        return str(exc.value)

    copy = tmp_path / "edited.safetensors"
    copy.write_bytes(CHECKPOINT.read_bytes() + b" ")
    assert "is not the approved" in refused(copy, _sha(CHECKPOINT))
    assert "must approve it by baseline_sha256" in refused(CHECKPOINT, "")
    net, manifest = load_chunk_policy(CHECKPOINT)
    for name, edit, why in (("bare", {}, "no manifest"),
                            ("layout", {**manifest, "obs_layout": [["tcp_pos", 3]]}, "is not the cell's"),
                            ("nodemos", {**manifest, "demos": "no-such-folder"}, "and there are none"),
                            ("otherdemos", {**manifest, "data_hash": "0" * 64}, "not the ones it was trained on")):
        f = SHIPPED / f".test-{name}.safetensors"  # beside the shipped demos, which the manifest names relatively
        try:
            save_chunk_policy(f, net, edit)
            msg = refused(f, _sha(f))
        finally:
            f.unlink(missing_ok=True)
        assert why in msg, msg
        if name == "layout":
            assert "tcp_pos[3]" in msg and "wrench[6]" in msg  # both layouts named


def test_a_block_refuses_a_checkpoint_whose_hash_differs_in_one_line_before_anything_runs(tmp_path):
    copy = tmp_path / "act.safetensors"
    copy.write_bytes(CHECKPOINT.read_bytes())
    net, manifest = load_chunk_policy(copy)
    save_chunk_policy(copy, net, {**manifest, "demos": str((SHIPPED / "demos").resolve())})
    card = _card(tmp_path, copy, _sha(CHECKPOINT))
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "hil.app.cli", "block", "run", "--card", str(card), "--out", str(out)],
                       capture_output=True, text=True, cwd=REPO, timeout=300)
    assert r.returncode != 0
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "is not the approved" in lines[0], r.stderr[-2000:]
    assert not out.exists()  # refused before the block folder was made


def test_the_horizon_sweep_turns_the_verdict_to_no_rl_on_a_slice_built_to_fail_from_staleness(tmp_path):
    """The shipped checkpoint re-manifested to play 5 steps of each chunk open loop: on nominal it
    fails from staleness, and re-planning every step cures it, so the block ends NO_RL before training."""
    from hil.app import stages

    net, manifest = load_chunk_policy(CHECKPOINT)
    stale = tmp_path / "act-h5.safetensors"
    save_chunk_policy(stale, net, {**manifest, "demos": str((SHIPPED / "demos").resolve()),
                                   "execution": {**manifest["execution"], "horizon": 5}})
    card = _card(tmp_path, stale, _sha(stale), slice_name="nominal", episodes=30)
    s = stages.BlockState(load_config(), tmp_path / "run", card, echo=lambda *a: None)
    for stage in (stages.freeze_card, stages.evaluate_baseline, stages.diagnose_chunks):
        s = stage(s)
        assert not s.finished or stage is stages.diagnose_chunks, stage.__name__
    assert s.finished and s.report["verdict"] == "NO_RL"
    assert s.report["reasons"][0].startswith("stale chunks — shorten the executed horizon")
    d = s.report["diagnosis"]
    assert d["baseline"]["horizon"] == 5 and d["baseline"]["rate"] < 0.9
    assert [h["horizon"] for h in d["horizons"]][-1] == d["stale"]["horizon"] and d["stale"]["rate"] >= 0.9
    assert d["stale"]["replans_per_step"] > 0  # the cost: more inference per control step
    md = (tmp_path / "run" / "report" / "report.md").read_text()
    assert "Diagnosis before training" in md and f"approved checkpoint {stale}" in md


def test_stage_c_over_the_act_checkpoint_holds_late_chunks_and_rolls_back_to_it(tmp_path):
    """The fault tests on a residual over the approved checkpoint, over the signed loopback bus:
    the late-chunk test joins the four, and the rollback is the checkpoint as δa = 0."""
    from dataclasses import asdict

    import torch

    from hil.actors.shadow_tests import run_fault_tests
    from hil.policy import PolicyNet, save_policy

    cfg = load_config(overrides=["actor.mode=residual", "actor.residual_base=act", f"actor.base_checkpoint={CHECKPOINT}",
                                 "actor.residual_alpha=[0.3, 0.3, 0.3, 0.3]"])
    net = PolicyNet(33, 4, (8,))
    with torch.no_grad():
        net.mean.bias.copy_(torch.tensor([0.5, 0.0, 0.0, 0.0]))  # a residual that differs from δa = 0
    candidate = tmp_path / "candidate.safetensors"
    save_policy(candidate, net, 1, {"actor": asdict(cfg.actor)})
    results = run_fault_tests(cfg, str(CHECKPOINT), str(candidate), "nominal", tmp_path / "faults", 60_000)
    assert set(results) == {"stale", "stale-chunk", "reorder", "handoff", "rollback"}
    assert all(r["pass"] for r in results.values()), {k: r["detail"] for k, r in results.items()}
    assert results["stale-chunk"]["counts"]["rejected_chunks"] == 5 and results["stale-chunk"]["counts"]["held"] == 5
    assert "as a residual with δa = 0" in results["rollback"]["detail"]


def test_an_action_scale_mismatch_is_diagnosed_and_converting_the_actions_gives_no_rl(tmp_path):
    """The cell's action scale tripled against the one the demos were recorded with: each of the
    checkpoint's actions moves three times as far (doubled, nominal still passes 17–18 of 20). Converted into the
    cell's semantics it inserts again."""
    from hil.actors.build import semantic_scale
    from hil.app import stages

    cfg = load_config(overrides=["cell.action.scale_pos_m=0.03"])
    _, manifest = load_chunk_policy(CHECKPOINT)
    assert semantic_scale(manifest, cfg.cell).tolist() == pytest.approx([1 / 3, 1 / 3, 1 / 3, 1.0])
    card = _card(tmp_path, CHECKPOINT, _sha(CHECKPOINT), slice_name="nominal", episodes=20)
    s = stages.BlockState(cfg, tmp_path / "run", card, echo=lambda *a: None)
    for stage in (stages.freeze_card, stages.evaluate_baseline, stages.diagnose_chunks):
        s = stage(s)
    d = s.report["diagnosis"]
    assert d["horizons"] == []  # it already re-plans every step
    assert d["baseline"]["rate"] < 0.8 < d["semantics"]["converted"]["rate"]  # 12 of 20 against 20 of 20
    assert d["semantics"]["mismatch"] == {"scale_pos_m": {"recorded": 0.01, "executed": 0.03}}
    assert d["semantics"]["fixed"] and s.report["verdict"] == "NO_RL"
    assert s.report["reasons"][0].startswith("action semantics")


def test_the_chunk_kernel_is_built_once_per_host_and_numpy_serves_without_it(tmp_path):
    """`hil.chunk_native`: compiled into the data folder's cache and loaded; HIL_NATIVE=0 (or no
    compiler) leaves numpy, with the reason said; a bad observation is refused either way."""
    import shutil

    script = ("import numpy as np, json; from hil.chunking import load_chunk_policy; "
              "from hil.chunk_inference import ChunkInference; from hil.chunk_native import kernel_status; "
              f"net, _ = load_chunk_policy({str(SHIPPED / 'act-nominal.safetensors')!r}); inf = ChunkInference(net); "
              "out = inf(np.zeros(net.obs_dim, np.float32)); "
              "bad = None\ntry:\n    inf(np.zeros(3, np.float32))\nexcept ValueError as e:\n    bad = str(e)\n"
              "print(json.dumps({'backend': inf.backend, 'status': kernel_status(), 'out': out.tolist(), 'bad': bad}))")
    runs = {}
    for name, extra in (("first", {}), ("again", {}), ("off", {"HIL_NATIVE": "0"})):
        env = {**os.environ, "HIL_DATA_DIR": str(tmp_path), "PYTHONSAFEPATH": "1", **extra}
        p = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, cwd=REPO)
        assert p.returncode == 0, p.stderr
        runs[name] = json.loads(p.stdout.strip().splitlines()[-1])
    if shutil.which("cc") is None and shutil.which("gcc") is None:
        assert runs["first"]["backend"] == "numpy" and "compiler" in runs["first"]["status"]["why"]
    else:
        assert runs["first"]["status"]["state"] == "built" and runs["again"]["status"]["state"] == "cached"
        assert runs["first"]["backend"] == runs["again"]["backend"] == "C kernel"
        assert len(list((tmp_path / "native").glob("chunk_kernel-*.so"))) == 1
    assert runs["off"]["backend"] == "numpy" and runs["off"]["status"]["state"] == "off"
    np.testing.assert_allclose(runs["first"]["out"], runs["off"]["out"], atol=2e-6)
    for run in runs.values():
        assert run["bad"] == "observation of shape (3,), the chunk policy reads (25,)"
