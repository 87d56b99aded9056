"""End-to-end over real zenoh processes: `hil block run`, and killing the learner mid-block."""

import json
import os
import queue
import signal
import subprocess
import sys
import time

import pytest

from hil.transport import free_ports
from hil.records import count_mcap_steps
from hil.config import TransportConfig, load_config, to_toml
from hil.keys import Keys
from hil.messages import Halt
from hil.transport import ZenohTransport

from conftest import demo_signed

SMALL = ["cell.slice=nominal", "actor.mode=residual", "learner.warmup_transitions=100",
         "learner.checkpoint_every_updates=80", "learner.utd=1", "learner.batch_size=64",
         "learner.hidden=[64, 64]", "block.eval_episodes=3", "block.actors=2"]
# SMALL for `hil block run`: the card names the slice and the evaluation size, and a --set that
# contradicts the card is refused.
BLOCK_SMALL = [s for s in SMALL if not s.startswith(("cell.slice=", "block.eval_episodes="))]
ENV = {**os.environ, "PYTHONSAFEPATH": "1"}


def _hil(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "hil.app.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=ENV)


def _shrunk(card_text: str) -> str:
    """A shipped card's text with every evaluation, search and fit cut to a few episodes or steps."""
    return (card_text.replace("eval_episodes = 200", "eval_episodes = 3")
            .replace("supervised_episodes = 40", "supervised_episodes = 2")
            .replace("competence_episodes = 50", "competence_episodes = 2")
            .replace("regression_episodes = 60", "regression_episodes = 2")
            .replace("shadow_episodes = 20", "shadow_episodes = 2")
            .replace("generations = 6", "generations = 1").replace("population = 6", "population = 4")
            .replace("rollout_episodes = 16", "rollout_episodes = 2")
            .replace("stability_episodes = 6", "stability_episodes = 1")
            .replace("validation_probes = 10", "validation_probes = 1").replace("steps = 2000", "steps = 30")
            .replace("min_transitions = 1000", "min_transitions = 100")
            .replace("min_transitions = 500", "min_transitions = 100").replace("batch_size = 256", "batch_size = 32")
            .replace("watched_episodes = 300", "watched_episodes = 4").replace("epochs = 60", "epochs = 3"))


@pytest.mark.slow
@pytest.mark.xdist_group("shared_block")
def test_block_run_two_actors_and_learner(shared_block):
    out, stdout, sets = shared_block
    assert "card sets cell.slice = tight-offset" in stdout  # the config's slice was overridden, visibly
    assert (out / "report" / "report.json").exists() and "report:" in stdout
    sel = json.loads((out / "summary.json").read_text())["checkpoints"]
    best = max(row["validation_success"] for row in sel["selection"])
    assert sel["candidate"] in [row["checkpoint"] for row in sel["selection"] if row["validation_success"] == best]
    assert sel["selection"][-1]["checkpoint"] == sel["final"]  # the final checkpoint is always a contender
    summary = json.loads((out / "summary.json").read_text())
    t = summary["transitions"]
    assert t["received_deduplicated"] == t["mcap_steps"] == 1200 and t["match"]
    assert (out / "config.toml").exists() and (out / "config.sha256").exists()
    for aid, a in summary["actors"].items():
        assert a["mcap_steps"] == a["sent_transitions"] == 600, aid
        assert a["mcap_closed"] == a["mcap_episodes"]
        assert a["swapped_versions"] == sorted(a["swapped_versions"])  # only ever newer versions
    assert any(a["swapped_versions"] for a in summary["actors"].values())
    assert summary["checkpoints"]["versions"] and summary["evaluation"]["baseline"]["episodes"] == 4
    assert "summary:" in stdout
    report = json.loads((out / "report" / "report.json").read_text())  # every pre-registered arm beside RL
    rows = {row["arm"]: row for row in report["attribution"]["rows"]}
    assert {"online-rl", "residual-zero", "calibration", "tuning", "dataset", "offline-iql", "offline-cql"} <= set(rows)
    assert rows["residual-zero"]["details"]["identical_to_baseline"]
    assert rows["calibration"]["details"]["error_after_mm"] < rows["calibration"]["details"]["error_before_mm"]
    assert "## Attribution" in (out / "report" / "report.md").read_text() and (out / "report" / "attribution.png").exists()
    # the start-up timeline: every process starts at once; the actors take their first step only
    # once the learner, keeper and operators beat (the start gate)
    startup = json.loads((out / "launcher-status.json").read_text())["startup"]
    ready = max(startup[p]["first_beat_s"] for p in ("learner", "keeper", "op-a0", "op-a1"))
    assert startup["gate"]["opened_s"] >= ready
    for name in ("learner", "keeper", "op-a0", "op-a1", "a0", "a1"):
        assert startup[name]["spawned_s"] <= startup[name]["first_beat_s"], name
    for aid in ("a0", "a1"):
        assert startup[aid]["spawned_s"] < ready <= startup["gate"]["opened_s"] <= startup[aid]["first_work_s"], aid
    assert startup["learner"]["first_beat_s"] <= startup["learner"]["first_work_s"]
    assert summary["learner"]["startup"]["first_env_step_s"] == min(startup[a]["first_work_s"] for a in ("a0", "a1"))
    assert "the first env step" in (out / "report" / "report.md").read_text()
    cpu = json.loads((out / "launcher-status.json").read_text())["cpu_s"]  # every process's CPU, sampled
    assert set(cpu) == {"learner", "keeper", "op-a0", "op-a1", "a0", "a1", "launcher"}
    assert all(v > 0 for v in cpu.values()) and cpu["learner"] > cpu["keeper"]
    assert summary["learner"]["process_cpu_s"] == cpu
    assert "CPU of the block's processes over training: learner" in (out / "report" / "report.md").read_text()
    again = _hil("block", "run", "--out", str(out), *sets)  # never overwrites a finished run
    assert again.returncode == 1 and "already holds" in again.stderr


def _spawn(args, log):
    return subprocess.Popen([sys.executable, "-m", *args], stdout=open(log, "w"), stderr=subprocess.STDOUT, env=ENV)


@pytest.mark.slow
def test_killing_the_learner_mid_block_loses_nothing(tmp_path):
    cfg = load_config(overrides=SMALL + ["transport.block=killtest", "learner.checkpoint_every_s=1.0"])
    frozen = tmp_path / "config.toml"
    frozen.write_text(to_toml(cfg))
    ports = dict(zip(["learner", "a0", "a1", "me"], free_ports(4)))
    ep = {k: f"tcp/127.0.0.1:{p}" for k, p in ports.items()}

    def tr(name):
        others = [v for k, v in ep.items() if k != name]
        return ["--set", f"transport.listen={json.dumps([ep[name]])}", "--set", f"transport.connect={json.dumps(others)}"]

    learner_args = ["hil.learner", "--config", str(frozen), "--out", str(tmp_path / "learner"), *tr("learner")]
    learner = _spawn(learner_args, tmp_path / "learner1.log")
    me = ZenohTransport(TransportConfig(listen=(ep["me"],), connect=tuple(v for k, v in ep.items() if k != "me")))
    health: queue.Queue = queue.Queue()
    me.subscribe(Keys("killtest").health("learner"), health)
    actors = []
    try:
        health.get(timeout=60)
        actors = [_spawn(["hil.actors", "--config", str(frozen), "--id", a, "--out", str(tmp_path / a),
                          "--steps", "700", "--seed", str(i), *tr(a)], tmp_path / f"{a}.log")
                  for i, a in enumerate(["a0", "a1"])]
        # Let the learner persist some, then kill it without warning.
        deadline = time.time() + 120
        while not list((tmp_path / "learner" / "replay").glob("seg-*.safetensors")) and time.time() < deadline:
            time.sleep(0.2)
        time.sleep(1.0)
        learner.send_signal(signal.SIGKILL)
        learner.wait()
        time.sleep(1.0)
        learner = _spawn(learner_args, tmp_path / "learner2.log")
        for a in actors:
            assert a.wait(timeout=300) == 0, (tmp_path / "a0.log").read_text()[-2000:]
        me.publish(Keys("killtest").halt, Halt("launcher", "complete").to_bytes())
        assert learner.wait(timeout=120) == 0
    finally:
        for p in [learner, *actors]:
            if p.poll() is None:
                p.kill()
        me.close()
    status = json.loads((tmp_path / "learner" / "status.json").read_text())
    steps, _, _ = count_mcap_steps(tmp_path)
    assert steps == 1400
    assert status["received"] == steps  # nothing lost, nothing counted twice
    assert status["resumed_from"] is not None  # the restarted learner loaded its persisted state ...
    assert 0 < status["resumed_transitions"] < steps  # ... and replay, and the actors re-sent the rest
    assert status["version"] > status["resumed_from"]  # training went on after the restart


def _processes_under(folder) -> list[int]:
    """PIDs whose command line names `folder` (the block's processes all take --out under it)."""
    pids = []
    for proc in os.listdir("/proc"):
        if proc.isdigit():
            try:
                cmd = open(f"/proc/{proc}/cmdline", "rb").read().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if str(folder) in cmd and "hil.app.cli" not in cmd:
                pids.append(int(proc))
    return pids


@pytest.mark.slow
def test_sigterm_to_the_launcher_stops_every_block_process(tmp_path):
    from hil.budgets.card import DEFAULT_CARD

    out = tmp_path / "block"
    card = tmp_path / "card.toml"  # a small card: the default one evaluates its baseline on 200 episodes first
    card.write_text(_shrunk(DEFAULT_CARD.read_text()))
    demo_signed(card)
    sets = [x for s in BLOCK_SMALL + ["block.total_env_steps=200000"] for x in ("--set", s)]
    launcher = subprocess.Popen([sys.executable, "-m", "hil.app.cli", "block", "run", "--out", str(out), "--card",
                                 str(card), *sets],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV)
    try:
        deadline = time.time() + 180
        while not list(out.glob("actors/*/episodes/ep-*.mcap")) and time.time() < deadline:
            assert launcher.poll() is None, launcher.stdout.read()[-3000:]
            time.sleep(0.2)
        assert len(_processes_under(out)) >= 4  # learner, keeper, two actors
        launcher.send_signal(signal.SIGTERM)
        text = launcher.communicate(timeout=60)[0]
        left = _processes_under(out)
    finally:
        if launcher.poll() is None:
            launcher.kill()
        for pid in _processes_under(out):  # never leave a failed run's processes behind
            os.kill(pid, signal.SIGKILL)
    assert launcher.returncode != 0 and "interrupted" in text, text[-3000:]
    assert left == []
    steps, episodes, closed = count_mcap_steps(out / "actors")
    assert steps > 0 and closed == episodes  # every episode record was closed, none left torn


@pytest.mark.slow
def test_a_block_over_the_approved_act_checkpoint_runs_every_stage_and_arm(tmp_path):
    """The ACT card end to end, cut small: the residual over the checkpoint, the diagnosis, every
    arm (the dataset arm retrains the checkpoint), Stage C's late-chunk test, and the report."""
    from pathlib import Path

    from hil.records import read_episode

    repo = Path(__file__).resolve().parents[1]
    card = tmp_path / "card.toml"
    card.write_text(_shrunk((repo / "budgets" / "cards" / "act.toml").read_text())
                    .replace('baseline = "budgets/', f'baseline = "{repo}/budgets/'))
    demo_signed(card)
    out = tmp_path / "block"
    sets = ["learner.warmup_transitions=100", "learner.checkpoint_every_updates=80", "learner.utd=1",
            "learner.batch_size=64", "learner.hidden=[64, 64]", "block.actors=1", "block.total_env_steps=600",
            "block.select_checkpoints=2", "block.select_episodes=2",  # the choice is tested elsewhere
            "learner.compile=false"]  # and compilation (its first update took 40 s of this test)
    r = _hil("block", "run", str(repo / "hil" / "configs" / "act.toml"), "--out", str(out), "--card", str(card),
             *[x for s in sets for x in ("--set", s)])
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    report = json.loads((out / "report" / "report.json").read_text())
    assert report["baseline"]["kind"] == "act" and report["baseline"]["label"].startswith("approved checkpoint")
    assert report["diagnosis"]["baseline"]["horizon"] == 1 and report["diagnosis"]["horizons"] == []
    rows = {row["arm"]: row for row in report["attribution"]["rows"]}
    assert {"online-rl", "residual-zero", "calibration", "tuning", "dataset", "offline-iql", "offline-cql"} <= set(rows)
    assert all(row["status"] == "ok" for row in rows.values()), {k: v.get("reason") for k, v in rows.items()}
    assert rows["dataset"]["details"]["retrained"].startswith("the approved ACT checkpoint")
    zero = rows["residual-zero"]["details"]
    assert zero["differing"] == 0 and zero["episodes_compared"] >= 1, zero  # δa = 0 reproduced every compared episode
    # Π_C held a late ACT action in an episode on a loaded host: such episodes are left out, and
    # with more of them left out than compared the arm says so instead of claiming identity.
    assert zero["identical_to_baseline"] or zero["excluded"] > zero["episodes_compared"], zero
    assert "stale-chunk" in report["stages"]["C"].get("tests", report["stages"]["C"])
    md = (out / "report" / "report.md").read_text()
    assert "Baseline: approved checkpoint" in md and "Diagnosis before training" in md
    backend = report["diagnosis"]["inference"]["backend"]  # where this host ran the chunk policy
    assert backend.startswith(("the C kernel", "numpy, ")) and f"per control step, in {backend}" in md
    steps, _ = read_episode(sorted((out / "actors").rglob("ep-*.mcap"))[0])
    assert all(s["chunk_age_steps"] == 0 for s in steps if "rejected_stale" not in s["projection_flags"])


@pytest.mark.slow
def test_a_learner_that_does_not_beat_in_time_stops_the_start_up_in_one_message_with_its_log(tmp_path):
    from hil.budgets.card import DEFAULT_CARD

    out = tmp_path / "block"
    card = tmp_path / "card.toml"
    card.write_text(_shrunk(DEFAULT_CARD.read_text()))
    demo_signed(card)
    sets = [x for s in BLOCK_SMALL + ["block.startup_timeout_s=1"] for x in ("--set", s)]
    r = _hil("block", "run", "--out", str(out), "--card", str(card), *sets, timeout=300)
    assert r.returncode == 1, r.stdout[-2000:] + r.stderr[-2000:]
    assert "sent no heartbeat within 1 s (block.startup_timeout_s; a loaded host starts slower)" in r.stderr
    assert str(out / "logs") in r.stderr  # where to look
    assert _processes_under(out) == []  # nothing of the block is left running
