"""Promotion stages on real MuJoCo rollouts: Stage B catches a residual that breaks the
nominal slice; Stage C's shadow timeline and its four tests; Stage A on a small block."""

from dataclasses import asdict, replace
from pathlib import Path

import torch

from hil.app import stages
from hil.app.regression import regression
from hil.budgets.card import DEFAULT_CARD, load_card
from hil.budgets.evidence import shadow_stage
from hil.budgets.stage_b import paired_difference, regression_stage
from hil.cell.randomization import STRESS_FACTORS
from hil.budgets.report import blinded_evaluation
from hil.config import load_config
from hil.policy import PolicyNet, save_policy
from hil.records import read_episode


def _pushing_residual(path: Path) -> Path:
    """A residual that always pushes +x at full scale: it lands the peg beside every hole."""
    net = PolicyNet(33, 4, (8,))
    with torch.no_grad():
        net.mean.weight.zero_()
        net.mean.bias.copy_(torch.tensor([3.0, 0.0, 0.0, 0.0]))  # tanh(3) ≈ 1 on x
    cfg = load_config(overrides=["actor.mode=residual", "actor.residual_alpha=[1.0, 1.0, 1.0, 1.0]"])
    save_policy(path, net, 1, {"actor": asdict(cfg.actor)})
    return path


def test_stage_b_catches_a_residual_that_breaks_the_nominal_slice(tmp_path):
    card = load_card(DEFAULT_CARD)
    card = replace(card, thresholds=replace(card.thresholds, regression_episodes=4))
    cfg = load_config(overrides=["cell.slice=tight-offset", "actor.residual_alpha=[1.0, 1.0, 1.0, 1.0]"])
    bad = _pushing_residual(tmp_path / "bad.safetensors")
    state = stages.BlockState(cfg, tmp_path, DEFAULT_CARD, echo=lambda *a: None, card=card, candidate_file=str(bad))
    regression(state)
    th = card.thresholds
    b = regression_stage(tmp_path, card.failure_slice, lambda d: blinded_evaluation(d, th.peak_force_n, 0.1),
                         th.regression_margin, th.stress_margin)
    factors = {f"tight-offset-stress-{f}" for f in STRESS_FACTORS}
    assert set(b["slices"]) == {"loose", "nominal", "tight", "nominal-offset", *factors}
    assert b["slices"]["nominal"]["paired"]["status"] == "worse" and b["slices"]["nominal"]["paired"]["n"] == 4
    assert b["slices"]["nominal"]["baseline"]["rate"] >= 0.75 and b["slices"]["nominal"]["candidate"]["rate"] == 0.0
    assert b["regression"]["pass"] is False and "nominal" in b["regression"]["detail"]
    assert all(row["evidence"] == "simulation" for row in b["slices"].values())


def test_stage_b_reports_an_underpowered_slice_and_the_n_it_needs(tmp_path):
    """The approved baseline against itself (a residual-zero candidate file), four seeds per
    factor: every pair agrees, yet four pairs cannot show non-inferiority within 0.05."""
    card = load_card(DEFAULT_CARD)
    card = replace(card, thresholds=replace(card.thresholds, regression_episodes=4, regression_batch=2))
    cfg = load_config(overrides=["cell.slice=tight-offset"])
    net = PolicyNet(33, 4, (8,))
    with torch.no_grad():
        net.mean.weight.zero_()
        net.mean.bias.zero_()
    zero = tmp_path / "zero.safetensors"
    save_policy(zero, net, 1, {"actor": asdict(load_config(overrides=["actor.mode=residual"]).actor)})
    state = stages.BlockState(cfg, tmp_path, DEFAULT_CARD, echo=lambda *a: None, card=card, candidate_file=str(zero))
    regression(state)
    th = card.thresholds
    b = regression_stage(tmp_path, card.failure_slice, lambda d: blinded_evaluation(d, th.peak_force_n, 0.1),
                         th.regression_margin, th.stress_margin)
    row = b["slices"]["tight-offset-stress-latency"]["paired"]
    assert row["n"] == 4 and row["gained"] == row["lost"] == 0  # batches of 2 up to the cap of 4
    assert row["status"] == "underpowered" and row["ci95"][0] < -0.05 and 30 <= row["n_needed"] <= 45
    assert b["stress"]["pass"] is False and "underpowered" in b["stress"]["detail"] and "needs n ≈" in b["stress"]["detail"]
    # With enough agreeing pairs the same slice is settled, and a real loss beyond the margin is "worse".
    same = {i: i % 3 > 0 for i in range(60)}
    assert paired_difference(same, same, 0.05)["status"] == "non-inferior"
    assert paired_difference(same, {i: False for i in range(60)}, 0.05)["status"] == "worse"


def test_shadow_puts_the_candidate_beside_the_sent_baseline_and_its_tests_pass(tmp_path):
    from hil.actors.shadow import run_shadow

    cfg = load_config(overrides=["actor.residual_alpha=[1.0, 1.0, 1.0, 1.0]"])
    bad = _pushing_residual(tmp_path / "bad.safetensors")
    tests = run_shadow(cfg, "", str(bad), "nominal", 2, tmp_path / "shadow")
    assert all(t["pass"] for t in tests.values()), tests
    steps, _ = read_episode(sorted((tmp_path / "shadow").glob("*.mcap"))[0])
    # the candidate proposes +x at full scale; the baseline's own action is what was sent
    assert all(s["proposal"][0] - s["base_action"][0] > 0.9 for s in steps)  # a + 1·δa with δa_x ≈ 1
    # what moved the arm: the skill, through Π_C (which may only shrink it, e.g. a rate clip at the first step)
    for s in steps:
        sent, base = s["sent"][0], s["base_action"][0]
        assert abs(sent - base) < 0.2 or (s["projection_flags"] and abs(sent) <= abs(base) and sent * base >= 0), s
    c = shadow_stage(tmp_path, 0.10)
    assert c["steps"] == sum(len(read_episode(f)[0]) for f in (tmp_path / "shadow").glob("*.mcap"))
    assert c["stale_proposals"] == 0 and set(c["tests"]) == {"stale", "reorder", "handoff", "rollback"}


def test_a_protective_stop_in_one_shadow_episode_does_not_flag_the_next():
    import numpy as np

    from hil.actors.shadow import ShadowProposer
    from hil.cell.protocol import SafetyContext
    from hil.safety import PANDA_Q_MAX, PANDA_Q_MIN

    cfg = load_config()
    proposer = ShadowProposer(cfg, None, cell=None)
    q = (PANDA_Q_MIN + PANDA_Q_MAX) / 2
    hot = SafetyContext(np.array([0.5, 0.0, 0.1]), q, np.eye(6, 7), 500.0, 0.01, 0.05, 0.1)
    assert proposer.safety.project(np.zeros(4, np.float32), hot).flags.protective_stop
    proposer.reset()
    calm = replace(hot, wrist_force_n=0.0)
    assert not proposer.safety.project(np.zeros(4, np.float32), calm).flags.protective_stop
