"""Gates that can fail: each is made to fail once on real records (real MuJoCo, real MCAP)."""

import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from hil.actors.build import make_components
from hil.actors.evaluate import recording_loop
from hil.budgets.deadlines import deadline_gate
from hil.config import load_config
from hil.records import STEP_TOPIC, read_topics


class _SlowPolicy:
    """A residual policy that thinks for `delay_s` before each zero δa (a slowed policy)."""

    def __init__(self, delay_s: float, act_dim: int = 4) -> None:
        self.delay_s, self.act_dim = delay_s, act_dim

    def act(self, pobs, deterministic=True, generator=None):
        time.sleep(self.delay_s)
        return np.zeros(self.act_dim, np.float32)


def _residual_episode(out: Path, delay_s: float, steps: int = 12) -> None:
    cfg = load_config(None, ["actor.mode=residual"])
    env, safety, base, slot = make_components(cfg, "tight-offset")
    slot.policy = _SlowPolicy(delay_s)
    loop = recording_loop("a0", env, cfg, safety, base, slot, out, seed=50_000)
    try:
        loop.run_episode(1, 50_000, max_steps=steps)
    finally:
        env.close()


def test_the_deadline_gate_measures_from_the_observation_and_fails_under_a_slowed_policy(tmp_path):
    _residual_episode(tmp_path / "fast" / "eval" / "candidate", 0.0)
    _residual_episode(tmp_path / "slow" / "eval" / "candidate", 0.08)
    fast = deadline_gate(tmp_path / "fast", 0.05, 0, 0.001)
    slow = deadline_gate(tmp_path / "slow", 0.05, 0, 0.001)
    assert fast["pass"] is True and fast["evaluation"]["age_max_ms"] < 50
    assert slow["pass"] is False and slow["evaluation"]["misses"] == slow["evaluation"]["steps"] == 12
    assert slow["evaluation"]["age_p50_ms"] >= 80 and "12 of 12 actions older than 50 ms" in slow["detail"]
    # Π_C measured the same age and held every late action: nothing was sent.
    steps = read_topics(next((tmp_path / "slow" / "eval" / "candidate").glob("*.mcap")))[STEP_TOPIC]
    assert all("rejected_stale" in s["projection_flags"] and not any(s["sent"]) for s in steps)
    assert all(s["action_age_s"] >= 0.08 and 0 <= s["queue_delay_s"] < 0.01 for s in steps)


class _DiagonalPress:
    """A residual that games the pose-progress term: it pushes sideways while the skill presses,
    so the peg jams at the hole mouth (close to it, never in it)."""

    def act(self, pobs, deterministic=True, generator=None):
        return np.array([1.0, 1.0, 0.0, 0.0], np.float32)


def _training_records(run: Path, sets: list[str]) -> object:
    """Six plain nominal-skill episodes and six with the diagonal press, as actor a0's training files."""
    cfg = load_config(None, ["actor.mode=residual", *sets])
    env, safety, base, slot = make_components(cfg, "nominal")
    loop = recording_loop("a0", env, cfg, safety, base, slot, run / "actors" / "a0" / "episodes", seed=60_000)
    try:
        for i in range(12):
            slot.policy = _DiagonalPress() if i % 2 else None
            loop.run_episode(i + 1, 60_000 + i)
    finally:
        env.close()
    return cfg


def test_stage_a_catches_a_policy_that_games_one_reward_term(tmp_path):
    from hil.budgets.card import Thresholds
    from hil.budgets.evidence import replay_stage

    honest = _training_records(tmp_path / "honest", [])
    gamed = _training_records(tmp_path / "gamed", ["cell.reward.pose_progress=1000.0", "cell.reward.success=0.01",
                                                   "cell.reward.depth_progress=0.0"])
    ok = replay_stage(tmp_path / "honest", honest.cell.reward, Thresholds())["disagreement"]
    bad = replay_stage(tmp_path / "gamed", gamed.cell.reward, Thresholds())["disagreement"]
    assert ok["pass"] is True and ok["misranking"] < 0.25
    assert bad["pass"] is False and bad["misranking"] > 0.4
    assert "rank a failed episode at or above a successful one" in bad["detail"] and "most in phase" in bad["detail"]


class _DepthClassifier:
    """The classifier's runtime seam (probability, decision, events), scripted: the peg's true depth
    decides, so the recorded reward is a known function of the recorded probability."""

    threshold = 0.7
    monitor = type("Monitor", (), {"disagreements": 0, "total": 0})()

    def __init__(self, cell) -> None:
        self.cell = cell

    def probability(self, frames, state=None):
        from hil.cell.layout import DEPTH

        return 0.95 if float(self.cell.true_state()[DEPTH]) < -0.012 else 0.05

    def observe(self, episode, step, prob, evaluator_success, cell_time_s):
        return prob >= self.threshold

    def end_episode(self, *args):
        pass

    def drain_events(self):
        return []


def test_stage_a_recomputes_a_sparse_classifier_reward_from_the_recorded_probabilities(tmp_path):
    from hil.actors.hooks import Events
    from hil.actors.rewarding import ClassifierHook
    from hil.budgets.card import Thresholds
    from hil.budgets.evidence import replay_stage
    from hil.cell.protocol import cell_of

    cfg = load_config(None, ["actor.mode=residual"])
    env, safety, base, slot = make_components(cfg, "nominal")
    loop = recording_loop("a0", env, cfg, safety, base, slot, tmp_path / "actors" / "a0" / "episodes", seed=61_000)
    loop.attach([*loop.hooks.hooks, ClassifierHook(_DepthClassifier(cell_of(env)), cfg.cell.reward.success,
                                                   Events("a0"), sparse=True)])
    try:
        for i in range(4):
            loop.run_episode(i + 1, 61_000 + i)
    finally:
        env.close()
    sparse = replay_stage(tmp_path, cfg.cell.reward, Thresholds(), True, 0.7)
    assert sparse["recorded_steps"] > 40 and sparse["reward_recomputed_mismatches"] == 0
    assert sparse["confusion"].get("reward+/evaluator+", 0) >= 1  # the decision is the signal
    assert replay_stage(tmp_path, cfg.cell.reward, Thresholds(), True, None)["reward_recomputed_mismatches"] == 0
    # read as a shaped reward (what Stage A did before), every step mismatches; a wrong threshold too
    assert replay_stage(tmp_path, cfg.cell.reward, Thresholds())["reward_recomputed_mismatches"] > 40
    wrong = replay_stage(tmp_path, cfg.cell.reward, Thresholds(), True, 0.01)
    assert wrong["reward_recomputed_mismatches"] > 0 and wrong["pass"] is False


def _passing_report(tmp_path: Path) -> dict:
    """The parts of a block's report the checklist reads, as a block that passes every item writes them."""
    from hil.budgets.checklist import safety_evidence
    from hil.budgets.trial import freeze_rollback, rollback_of
    from hil.budgets.card import DEFAULT_CARD, load_card

    card = load_card(DEFAULT_CARD)
    cfg = load_config(None)
    freeze_rollback(tmp_path, card, cfg)
    (tmp_path / "keys").mkdir()
    (tmp_path / "keys" / "issued.json").write_text('{"learner": ["learner"], "actor a0": ["actor:a0"], '
                                                   '"operator a0": ["operator:a0"]}')
    arm = {"rate": 0.6, "peak_force_events_per_episode": 0.1}
    owners = {"task": "t", "safety": "s", "learning": "l", "reset": "r", "stop": "s"}
    return {"card": {"id": "c", "version": 1, "hash": "ab" * 32, "frozen_hash": "ab" * 32, "owners": owners,
                     "failure_slice": "tight-offset"},
            "success": {"tight-offset": {"baseline": arm, "candidate": {**arm, "rate": 0.9}}},
            "stages": {"A": {"pass": True, "detail": "ok"}, "support": {"pass": True, "detail": "ok"},
                       "B": {"stress": {"pass": True}, "regression": {"pass": True},
                             "slices": {"nominal": {"evidence": "simulation"}}},
                       "C": {"pass": True, "detail": "ok", "tests": {k: {"pass": True} for k in
                                                                    ("stale", "reorder", "handoff")}}},
            "reset_ledger": {"resets": 10, "reset_minutes": 1.0, "manual_contacts": 0, "initial_state_shifts": 0},
            "human_budget_by_role": {"supervision": {"used": 1.0, "limit": 60.0}},
            "attribution": {"rows": [{"arm": "residual-zero", "route": "residual-zero", "status": "ok",
                                      "details": {"identical_to_baseline": True}}]},
            "rollback": rollback_of(tmp_path), "interventions": {"takeovers": 3},
            "deadlines": {"training": {"steps": 100, "age_p99_ms": 0.4}},
            "meters": [{"meter": "force_impulse_ns"}], "evidence": "simulation",
            "safety_outside_policy": safety_evidence(tmp_path, "b1")}


def test_every_checklist_item_can_fail(tmp_path):
    """Each of the ten items passes on a good block and fails on one piece of contrary evidence."""
    import copy

    from hil.budgets.checklist import computed_checklist

    good = _passing_report(tmp_path)
    assert [c["status"] for c in computed_checklist(good, tmp_path)] == ["pass"] * 10

    def breaks(item: int, edit) -> None:
        r = copy.deepcopy(good)
        edit(r)
        status = [c["status"] for c in computed_checklist(r, tmp_path)]
        assert status[item - 1] == "fail", (item, status)
        assert status.count("fail") == 1, (item, status)

    breaks(1, lambda r: r["card"].update(frozen_hash="cd" * 32))  # the card changed after its freeze
    def swap_rollback(r):  # the frozen rollback file no longer matches its hash
        from hil.budgets.trial import rollback_of

        (tmp_path / r["rollback"]["checkpoint"]).write_text("{}")
        r["rollback"] = rollback_of(tmp_path)

    breaks(2, swap_rollback)
    good = _passing_report(tmp_path / "again")  # item 2's edit changed the frozen file: a fresh block
    breaks(3, lambda r: r["stages"]["A"].update({"pass": False}))
    breaks(4, lambda r: r["card"]["owners"].update(reset=""))  # nobody owns the resets
    breaks(5, lambda r: r["human_budget_by_role"]["supervision"].update(limit=0.0))
    breaks(6, lambda r: r["stages"]["support"].update({"pass": False}))
    breaks(7, lambda r: r["stages"]["B"]["slices"]["nominal"].update(evidence="real"))
    breaks(8, lambda r: r["stages"]["C"].update({"pass": False}))
    breaks(9, lambda r: r["card"]["owners"].update(safety="l", stop="l"))
    breaks(9, lambda r: r["safety_outside_policy"]["issued"].update({"learner": ["learner", "safety:a0"]}))
    breaks(10, lambda r: r.update(deadlines={"training": {"steps": 0}}))
    # A real figure with its hardware record is allowed.
    (tmp_path / "again" / "hardware").mkdir()
    (tmp_path / "again" / "hardware" / "cell-7.json").write_text("{}")
    r = copy.deepcopy(good)
    r["stages"]["B"]["slices"]["nominal"]["evidence"] = "real"
    assert computed_checklist(r, tmp_path / "again")[6]["status"] == "pass"


def _hil(*args: str, env: dict | None = None):
    import os
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "hil.app.cli", *args], capture_output=True, text=True,
                          env={**os.environ, **(env or {})}, timeout=120)


def test_an_unsigned_or_re_edited_card_is_refused_and_the_registry_shows_earlier_versions(tmp_path):
    from conftest import demo_signed
    from hil.app import stages
    from hil.app.processes import BlockError
    from hil.budgets.card import DEFAULT_CARD, card_hash, load_card
    from hil.budgets.report import card_provenance
    import pytest

    cfg = load_config(None)
    v1 = tmp_path / "v1.toml"
    import re

    own_version = re.compile(r"^version = \d+$", re.M)  # the card's own, the first: [[history]] keeps the others
    v1.write_text(own_version.sub("version = 70", DEFAULT_CARD.read_text(), count=1)
                  .replace("id = \"tight-offset-residual\"", "id = \"registry-test\""))
    with pytest.raises(BlockError, match="signs an earlier version"):  # edited: the old signatures no longer hold
        stages.freeze_card(stages.BlockState(cfg, tmp_path / "r0", v1, echo=lambda *a: None))
    bare = tmp_path / "bare.toml"
    bare.write_text(v1.read_text().split("# -- owners' signatures")[0])
    with pytest.raises(BlockError, match="owners.task .* has not signed"):
        stages.freeze_card(stages.BlockState(cfg, tmp_path / "r0", bare, echo=lambda *a: None))
    demo_signed(v1)
    first = stages.freeze_card(stages.BlockState(cfg, tmp_path / "r1", v1, echo=lambda *a: None))
    from hil.budgets.owners import registry_append

    registry_append({"event": "verdict", "card_id": "registry-test", "version": 70,
                     "sha256": card_hash(first.card), "block_dir": str((tmp_path / "r1").resolve()), "verdict": "NO_RL"})
    # The weights change after that result: a new version, signed again, shows the earlier one and its verdict.
    v2 = tmp_path / "v2.toml"
    v2.write_text(v1.read_text().replace("version = 70", "version = 71").replace("success = 5000.0", "success = 9000.0"))
    demo_signed(v2)
    second = stages.freeze_card(stages.BlockState(cfg, tmp_path / "r2", v2, echo=lambda *a: None))
    prov = card_provenance(second.card)
    assert prov["unsigned"] == [] and len(prov["signatures"]) == 5 and all(g["valid"] for g in prov["signatures"])
    assert [(v["version"], [b["verdict"] for b in v["blocks"]]) for v in prov["earlier_versions"]] == [(70, ["NO_RL"])]
    assert "demo key" in prov["signatures"][0]["signer"]
    assert any(h["after_results"] and "5 000" in h["change"] for h in prov["history"])
    assert load_card(v2).signatures[0].signs == card_hash(load_card(v2))


def test_owners_sign_with_their_own_keys_and_a_trial_card_awaits_review(tmp_path):
    from hil.budgets.card import DEFAULT_CARD
    from hil.budgets.trial import trial_review_status, write_trial_card
    from hil.budgets.card import load_card

    env = {"HIL_DATA_DIR": str(tmp_path / "data"), "HIL_TRUST_DEMO_KEYS": "0"}
    card = tmp_path / "card.toml"
    card.write_text(DEFAULT_CARD.read_text())
    r = _hil("card", "verify", str(card), env=env)  # the demo keys are not trusted here
    assert r.returncode == 1 and "not trusted" in r.stdout and "a block would refuse this card" in r.stdout
    for role in ("task", "safety", "learning", "reset", "stop"):
        assert _hil("card", "keygen", "--owner", role, "--name", f"{role} person", env=env).returncode == 0
        r = _hil("card", "sign", str(card), "--owner", role, env=env)
        assert r.returncode == 0, r.stderr
    assert "every owner has signed this version" in r.stdout
    r = _hil("card", "verify", str(card), env=env)
    assert r.returncode == 0 and r.stdout.count("ok ") == 5 and "demo key" not in r.stdout
    # The trial card: awaiting review until its reviewer (the safety owner) signs; an edit voids the review.
    trial = write_trial_card(tmp_path, load_card(card), ((0, 0, 0), (1, 1, 1)), "", {"checkpoint": "x", "sha256": "y"}, "z")
    assert trial_review_status(trial) == "awaiting review" and "[incident_log]" in trial.read_text()
    assert _hil("trial", "review", str(trial), "--owner", "task", env=env).returncode == 2  # not its reviewer
    r = _hil("trial", "review", str(trial), "--owner", "safety", env=env)
    assert r.returncode == 0 and "reviewed by safety" in r.stdout
    trial.write_text(trial.read_text().replace("max_force_n = 40.0", "max_force_n = 80.0"))
    import os

    os.environ["HIL_DATA_DIR"], old = str(tmp_path / "data"), os.environ["HIL_DATA_DIR"]
    try:
        assert trial_review_status(trial).startswith("review INVALID")
    finally:
        os.environ["HIL_DATA_DIR"] = old


# -- Stage C on the candidate: each fault test fails when the part it tests is broken --------------
class _AnyVersionSlot:
    """A policy slot that takes whatever checkpoint came last, older or not."""

    @staticmethod
    def make(obs_dim, act_dim, max_bytes):
        from hil.actors.slot import PolicySlot
        from hil.policy import policy_from_message

        class Slot(PolicySlot):
            def swap_if_newer(self) -> bool:
                msgs = [m for _, m in self.inbox.drain_keyed() if m.weights]
                if not msgs:
                    return False
                self.policy, self.version = policy_from_message(msgs[-1], self.obs_dim, self.act_dim), msgs[-1].version
                return True

        return Slot(obs_dim, act_dim, max_bytes)


def _pinned_slot(obs_dim, act_dim, max_bytes):
    """A policy slot that never lets its first checkpoint go (a rollback cannot reach it)."""
    from hil.actors.slot import PolicySlot

    class Slot(PolicySlot):
        def swap_if_newer(self) -> bool:
            if self.version:
                self.inbox.drain_keyed()
                return False
            return super().swap_if_newer()

    return Slot(obs_dim, act_dim, max_bytes)


def _deaf_gate(actor_id, cfg):
    """An authority gate that takes the operator's messages but always lets the policy act."""
    from hil.actors.authority import AuthorityGate

    class Gate(AuthorityGate):
        def command(self):
            return "policy", None

    return Gate(actor_id, cfg)


def test_stage_c_runs_the_candidate_through_the_bus_and_each_fault_test_can_fail(tmp_path):
    from hil.actors.shadow_faults import FaultParts
    from hil.actors.shadow_tests import run_fault_tests
    from hil.records import read_episode
    from hil.safety import SafetyLayer
    from test_stages import _pushing_residual

    cfg = load_config(overrides=["actor.residual_alpha=[0.3, 0.3, 0.3, 0.3]"])
    candidate = str(_pushing_residual(tmp_path / "candidate.safetensors"))
    good = run_fault_tests(cfg, "", candidate, "nominal", tmp_path / "good", 60_000)
    assert all(t["pass"] for t in good.values()), good
    c = {k: t["counts"] for k, t in good.items()}
    assert c["stale"]["held"] == 5 and c["reorder"]["refused"] >= 1 and c["handoff"]["purged"] == 8
    assert c["rollback"]["restored"] == c["rollback"]["after_rollback"] > 0 and c["rollback"]["would_differ"] > 0
    assert all(n["bus_refused"] == 0 for n in c.values())
    # The counts come from the tests' MCAP files: the held steps are there, flagged and not sent.
    steps, _ = read_episode(tmp_path / "good" / "stale" / "ep-000001.mcap")
    held = [s for s in steps if "rejected_stale" in s["projection_flags"]]
    assert [s["step"] - 1 for s in held] == [5, 6, 7, 8, 9] and not any(any(s["sent"]) for s in held)
    assert all(s["action_age_s"] > cfg.cell.safety.deadline_s for s in held)
    assert not (tmp_path / "good" / "bus-keys").exists()  # the throwaway keys do not outlive the tests

    broken = {
        "stale": FaultParts(safety=lambda c, a: SafetyLayer(replace(c, deadline_s=1e9), act_dim=a)),
        "reorder": FaultParts(slot=_AnyVersionSlot.make),
        "handoff": FaultParts(gate=_deaf_gate),
        "rollback": FaultParts(slot=_pinned_slot),
    }
    for name, parts in broken.items():
        result = run_fault_tests(cfg, "", candidate, "nominal", tmp_path / name, 60_000, parts)[name]
        assert result["pass"] is False and result["attempts"] == 2, (name, result)


def test_waiting_for_the_learner_holds_the_cell_and_does_not_age_the_next_action(tmp_path):
    """Flow control: an actor ahead of the learner's updates waits after a step, with the simulated
    cell held still; that wait is no part of the next action's age (as the keeper's leases are not),
    so a slow learner does not make every episode's second action 'late'."""
    from inproc import run_in_process_block
    from hil.records import read_episode

    cfg = load_config(overrides=["cell.slice=nominal", "actor.mode=residual", "learner.warmup_transitions=50",
                                 "learner.utd=8", "learner.batch_size=64", "learner.hidden=[64, 64]",
                                 "actor.max_lead_steps=10", "learner.compile=false"])
    _, statuses = run_in_process_block(cfg, tmp_path, [("a0", tmp_path / "a0", 400, 0)])
    deadline = cfg.cell.safety.deadline_s
    assert statuses[0]["flow_wait_s"] > 10 * deadline  # the actor did wait for the learner, often
    ages = [s["action_age_s"] for f in sorted((tmp_path / "a0" / "episodes").glob("*.mcap"))
            for s in read_episode(f)[0]]
    assert len(ages) == 400 and sum(a > deadline for a in ages) <= 1, sorted(ages)[-5:]


def test_stage_c_refuses_a_rollback_checkpoint_that_would_not_restore_the_baseline(tmp_path):
    """A checkpoint swap keeps the actor's composition (mode, base, α): a baseline approved with
    another α, or in another action space, is not what a rollback over the bus would restore."""
    from hil.actors.shadow_tests import run_fault_tests
    from hil.policy import PolicyNet, save_policy
    from test_stages import _pushing_residual

    from dataclasses import asdict

    from hil.policy import load_policy

    cfg = load_config()
    candidate = str(_pushing_residual(tmp_path / "candidate.safetensors"))  # trained with α = 1.0
    net = load_policy(candidate)[0]
    approved = tmp_path / "approved.safetensors"  # the same weights, approved with the default α
    save_policy(approved, net, 1, {"actor": asdict(load_config(overrides=["actor.mode=residual"]).actor)})
    other_alpha = run_fault_tests(cfg, str(approved), candidate, "nominal", tmp_path / "a", 60_000)["rollback"]
    assert other_alpha["pass"] is False and "actor.residual_alpha" in other_alpha["detail"], other_alpha
    plain = tmp_path / "policy-mode.safetensors"
    save_policy(plain, PolicyNet(25, 4), 1, {"actor": {"mode": "policy"}})
    other_space = run_fault_tests(cfg, str(plain), candidate, "nominal", tmp_path / "b", 60_000)["rollback"]
    assert other_space["pass"] is False and "not in the candidate's action space" in other_space["detail"]
