"""Experiment card, verdicts, the block-end report and `hil report` from raw MCAP."""

import json
import threading
import time
from pathlib import Path

import pytest

from conftest import demo_signed
from hil.budgets.card import DEFAULT_CARD, load_card

REPORT_FIELDS = ("card", "reward_version", "halt_reason", "meters", "success", "interventions", "reset_ledger",
                 "delta_v", "verdict", "reasons", "revise", "checklist", "stages", "feasibility", "gates", "versions",
                 "tampered", "config_hash", "rollback", "attribution")


# The card's arms at test size: one CMA-ES generation of two, a one-probe validation, short fits.
_SMALL_ARMS = {"population": 4, "generations": 1, "rollout_episodes": 2, "stability_episodes": 1,
               "validation_probes": 1, "epochs": 2, "steps": 30, "min_transitions": 100, "batch_size": 64,
               "watched_episodes": 8}


def _write_card(path: Path, **changes) -> Path:
    """The default card with `changes`; Stage B and C sized for a test unless asked otherwise."""
    changes = {"regression_episodes": 3, "shadow_episodes": 2, "supervised_episodes": 2, "competence_episodes": 2,
               **_SMALL_ARMS, **changes}
    text = DEFAULT_CARD.read_text()
    for key, value in changes.items():
        text = "\n".join(f"{key} = {value}" if line.startswith(f"{key} =") else line for line in text.splitlines())
    path.write_text(text + "\n")
    return demo_signed(path)


@pytest.mark.slow
def test_no_rl_early_when_the_baseline_meets_its_kpis(tmp_path: Path):
    from hil.app.block import run_block

    card = _write_card(tmp_path / "card.toml", failure_slice='"nominal"', eval_episodes=10)
    result = run_block(None, tmp_path / "run", [], echo=lambda *a: None, card_path=card)
    assert result["verdict"] == "NO_RL"
    assert not (tmp_path / "run" / "actors").exists()  # no interaction budget spent on training
    report = json.loads((tmp_path / "run" / "report" / "report.json").read_text())
    assert all(k in report for k in REPORT_FIELDS)
    assert report["success"]["nominal"]["baseline"]["rate"] >= 0.9 and "KPI" in report["reasons"][0]
    assert (tmp_path / "run" / "report" / "report.md").read_text().startswith("# Block report")


@pytest.mark.slow
def test_no_rl_before_training_when_the_card_cannot_pay_for_the_block(tmp_path: Path):
    from hil.app.block import run_block

    card = _write_card(tmp_path / "card.toml", eval_episodes=10, success="20.0", interventions="5.0")
    result = run_block(None, tmp_path / "run", ["operator.mode=scripted", "block.total_env_steps=20000"],
                       echo=lambda *a: None, card_path=card)
    report = json.loads((tmp_path / "run" / "report" / "report.json").read_text())
    assert result["verdict"] == "NO_RL" and "infeasible" in report["reasons"][0]
    assert not report["feasibility"]["feasible"] and report["feasibility"]["best_delta_v"] <= 0
    assert not (tmp_path / "run" / "actors").exists()  # no training step was spent


@pytest.mark.slow
@pytest.mark.xdist_group("shared_block")
def test_block_report_has_every_field_and_hil_report_reproduces_it_from_mcap(shared_block, tmp_path: Path):
    import shutil

    from hil.app.cli import main

    # residual on the skill: on tight-offset the supervisor takes over in about half the episodes
    shutil.copytree(shared_block[0], tmp_path / "run")  # `hil report` and the tampering below write into it
    printed = [line.split()[1].rstrip(":") for line in shared_block[1].splitlines() if line.startswith("verdict ")]
    first = json.loads((tmp_path / "run" / "report" / "report.json").read_text())
    assert all(k in first for k in REPORT_FIELDS) and first["verdict"] in ("PROMOTE", "REVISE", "NO_RL")
    assert [first["verdict"]] == printed  # the console said what the report says
    meters = {m["meter"]: m for m in first["meters"]}
    assert meters["env_steps"]["used"] == 1200 and meters["env_steps"]["limit"] == 24000
    assert [t["symbol"] for t in first["delta_v"]["terms"]] == ["ΔS", "ΔI", "ΔT", "C_human", "C_reset",
                                                                 "C_exposure", "C_maint", "C_compute"]
    rows = {row["arm"]: row for row in first["attribution"]["rows"]}  # the card's arms beside the RL candidate
    assert rows["dataset"]["status"] == "ok" and rows["dataset"]["details"]["correction_transitions"] > 0
    assert rows["dataset"]["cost_terms"]["C_human"] > 0  # charged the supervision its corrections came from
    # the data contract: the offline arm learns from demos and its own corrections of the baseline,
    # and pays for both ...
    assert [s["name"] for s in rows["offline-iql"]["sources"]] == ["demos", "baseline-corrections"]
    assert rows["offline-iql"]["cost_terms"]["C_human"] == rows["dataset"]["cost_terms"]["C_human"] > 0
    assert not rows["offline-iql"]["rl_dependent"] and rows["offline-iql"]["competence"]["checks"]
    # ... while the arm on the online replay pays the online block's costs and is RL-dependent
    replay, rl = rows["offline-replay-iql"], rows["online-rl"]
    assert replay["rl_dependent"] and [s["name"] for s in replay["sources"]] == ["demos", "online-replay"]
    for term in ("C_human", "C_exposure"):
        assert replay["cost_terms"][term] == pytest.approx(rl["cost_terms"][term]) and rl["cost_terms"]["C_human"] > 0
    assert first["verdict"] != "NO_RL" or "offline-replay" not in first["reasons"][0]
    # interventions measured: the person watched baseline, candidate and the arms
    assert {"baseline", "candidate", "dataset"} <= set(first["supervised_evaluation"])
    assert rows["dataset"]["supervised"]["episodes"] == 3
    # the ★ is the row the verdict rests on, and only it
    marked = [name for name, row in rows.items() if row["best"]]
    deciding = first["attribution"]["deciding"]
    assert marked == ([deciding] if deciding else []) and "arms" in first["gates"]
    assert set(first["stages"]) == {"A", "B", "support", "C"} and first["stages"]["A"]["masking_mismatches"] == 0
    assert len(first["checklist"]) == 10
    for png in ("success", "interventions", "force_events", "budget"):
        assert (tmp_path / "run" / "report" / f"{png}.png").read_bytes()[:4] == b"\x89PNG"
    assert first["keeper"]["halt"] is None and first["halt_reason"].startswith("complete")
    iv = first["interventions"]
    assert iv["takeovers"] > 0 and iv["to_demo_buffer"] is True  # the default: HIL-SERL's both buffers
    assert iv["learner_intervened_steps"] == iv["intervention_steps"]  # what the actors flagged reached replay
    md = (tmp_path / "run" / "report" / "report.md").read_text()
    assert "## Interventions" in md and "demo and online buffers" in md
    rrd = tmp_path / "run.rrd"
    assert main(["report", str(tmp_path / "run"), "--viz", str(rrd)]) == 0
    assert rrd.read_bytes()[:4] == b"RRF2" and rrd.stat().st_size > 10_000
    again = json.loads((tmp_path / "run" / "report" / "report.json").read_text())
    for key in ("success", "meters", "delta_v", "verdict", "reset_ledger", "keeper", "stages", "checklist",
                "attribution"):
        assert again[key] == first[key], key
    assert again["tampered"] == []
    victim = tmp_path / "run" / "summary.json"
    victim.write_text(victim.read_text() + " ")  # evidence edited after the block (still valid JSON)
    assert main(["report", str(tmp_path / "run")]) == 0
    tampered = json.loads((tmp_path / "run" / "report" / "report.json").read_text())
    assert tampered["verdict"] == "NO_RL" and "evidence changed" in tampered["reasons"][0]
    assert tampered["tampered"] == ["summary.json"]


@pytest.mark.slow
def test_a_keeper_halt_over_zenoh_stops_the_block_and_the_report_says_why(tmp_path: Path):
    from hil.app.block import run_block

    card = _write_card(tmp_path / "card.toml", eval_episodes=4, env_steps=250)  # the first 2 evaluation seeds both insert
    overrides = ["block.total_env_steps=2000", "block.actors=2", "learner.warmup_transitions=50",
                 "learner.hidden=[32, 32]", "learner.batch_size=32"]
    result = run_block(None, tmp_path / "run", overrides, echo=lambda *a: None, card_path=card)
    report = json.loads((tmp_path / "run" / "report" / "report.json").read_text())
    assert report["halt_reason"].startswith("halted by the keeper: meter env_steps")
    assert all(v <= 1 for v in report["keeper"]["overshoot_steps"].values())
    steps = {m["meter"]: m for m in report["meters"]}["env_steps"]["used"]
    assert 250 <= steps <= 252  # the limit plus at most one step per actor
    assert result["transitions"]["match"]  # nothing lost: received = MCAP steps


@pytest.mark.slow
def test_a_card_edited_after_freezing_is_refused(tmp_path: Path):
    from hil.app.block import BlockError, run_block

    card = _write_card(tmp_path / "card.toml", eval_episodes=4)  # the first 2 evaluation seeds both insert
    overrides = ["block.total_env_steps=400", "block.actors=1", "learner.warmup_transitions=50",
                 "learner.hidden=[32, 32]", "learner.batch_size=32"]

    def edit_when_running():
        while not (tmp_path / "run" / "actors").exists():
            time.sleep(0.1)
        card.write_text(card.read_text().replace("min_success_gain = 0.10", "min_success_gain = 0.01"))
        demo_signed(card)

    editor = threading.Thread(target=edit_when_running, daemon=True)
    editor.start()
    with pytest.raises(BlockError, match="changed while the block ran"):
        run_block(None, tmp_path / "run", overrides, echo=lambda *a: None, card_path=card)
    assert not (tmp_path / "run" / "report").exists()
    assert (tmp_path / "run" / "card.toml").read_text() != card.read_text()  # the frozen copy is the original
    # caught when training ended, not after every evaluation: no candidate was evaluated on it
    assert (tmp_path / "run" / "learner").exists() and not (tmp_path / "run" / "eval" / "candidate").exists()


@pytest.mark.slow
def test_promote_when_the_candidate_clearly_improves_and_revise_when_it_fails_non_inferiority(tmp_path: Path):
    from dataclasses import replace

    from hil.app.block import run_block
    from hil.budgets.report import build_report, write_report
    from dataclasses import asdict

    import torch

    from hil.config import load_config
    from hil.policy import PolicyNet, save_policy

    # The approved baseline of this small card is a residual on the nominal skill that pushes +x at
    # full scale (it lands beside every hole); the candidate, a fresh residual in the same actor, is
    # the skill itself: it inserts on the nominal slice. Both compose alike, so Stage C can roll back.
    overrides = ["block.total_env_steps=300", "block.actors=1", "actor.mode=residual", "learner.warmup_transitions=1000",
                 "learner.hidden=[32, 32]", "learner.batch_size=32"]
    weak = tmp_path / "push-aside.safetensors"
    net = PolicyNet(33, 4, (8,))
    with torch.no_grad():
        net.mean.weight.zero_()
        net.mean.bias.copy_(torch.tensor([3.0, 0.0, 0.0, 0.0]))  # tanh(3) ≈ 1 on x
    save_policy(weak, net, 1, {"actor": asdict(load_config(overrides=overrides).actor)})
    # Stage B at 6 pairs per slice: enough to settle the slices where the two arms differ this much.
    # A few deadline misses allowed: the gate reads the real clock (its own tests make it fail), and
    # under a parallel suite one of this 300-step block's actions was once 50 ms old: REVISE.
    card = _write_card(tmp_path / "card.toml", failure_slice='"nominal"', baseline=f'"{weak}"', eval_episodes=8,
                       run='["residual-zero", "calibration"]', regression_episodes=6, max_deadline_misses=3)
    # warm-up beyond the block: the candidate is the fresh residual (≈ 0), i.e. the skill itself
    result = run_block(None, tmp_path / "run", overrides, echo=lambda *a: None, card_path=card)
    report = json.loads((tmp_path / "run" / "report" / "report.json").read_text())
    arms = report["success"]["nominal"]
    assert arms["baseline"]["rate"] == 0.0 and arms["candidate"]["rate"] >= 0.75
    # The skill with the calibration probe, a cheaper route, meets the KPI on its own: NO_RL, naming it.
    assert result["verdict"] == "NO_RL" and "calibration" in report["reasons"][0], report["reasons"]
    assert "calibration defect" in report["reasons"][0] and not (tmp_path / "run" / "trial-card.toml").exists()
    # The same evidence under a card that pre-registers no cheaper arm: RL is compared with the baseline only.
    card = replace(load_card(card), arms=replace(load_card(card).arms, run=()))
    report = build_report(tmp_path / "run", card, json.loads((tmp_path / "run" / "summary.json").read_text()),
                          "complete")
    assert report["verdict"] == "PROMOTE", report["reasons"]
    assert [r["arm"] for r in report["attribution"]["rows"]] == ["online-rl"]
    write_report(tmp_path / "run", report)
    trial = (tmp_path / "run" / "trial-card.toml").read_text()  # Stage D: the unsigned bounded-trial card
    assert 'status = "awaiting review"' in trial and "rollback" in trial and report["trial_card"].endswith("trial-card.toml")
    assert all(report["stages"][k].get("pass") for k in ("A", "support", "C"))
    # The same evidence under a card that allows no increase in peak-force events at all.
    strict = replace(card, thresholds=replace(card.thresholds, max_force_event_increase=-1.0))
    again = build_report(tmp_path / "run", strict, json.loads((tmp_path / "run" / "summary.json").read_text()),
                         "complete")
    assert again["verdict"] == "REVISE" and any("peak-force" in r for r in again["reasons"])
    assert any(c.startswith("force:") for c in again["revise"])  # REVISE names what to change
