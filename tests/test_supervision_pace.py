"""Supervision at a person's pace, from a scripted session posting real pygame key events to
the teleop window (a real X window under Xvfb where installed) beside a real actor in the
MuJoCo cell: a takeover lasts until the person hands back, across an episode's end; a takeover
with no key held is hold, not training data; an E-stop is cleared only by the safety operator
the card names, and the window says who that is otherwise."""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import safetensors.numpy as stnp

from hil.config import load_config
from hil.records import read_topics
from inproc import run_in_process_block
from test_teleop_window import _near, _png, display  # noqa: F401 - the Xvfb fixture

STEP_TOPIC, AUTHORITY_TOPIC = "/hil/step", "/hil/authority"
NOTICE = (255, 190, 90)


def _cfg(script: Path, *extra):
    return load_config(overrides=[
        "cell.slice=nominal", "cell.max_episode_steps=20", "actor.mode=residual", "learner.warmup_transitions=50",
        "learner.utd=1", "learner.batch_size=32", "learner.hidden=[32, 32]", "operator.mode=stub",
        f"operator.script={script}", "operator.window=true", "operator.view_px=96", *extra])


def _script(tmp_path: Path, lines: list[dict]) -> Path:
    path = tmp_path / "session.jsonl"
    path.write_text("\n".join(json.dumps(x) for x in lines))
    return path


def _episodes(folder: Path) -> list[dict]:
    return [read_topics(f) for f in sorted(folder.glob("*.mcap"))]


def test_a_takeover_spans_an_episode_end_and_idle_steps_are_held_not_learned(tmp_path, display):
    from hil.operator.window import AUTHORITY_COLORS

    script = _script(tmp_path, [
        {"step": 12, "key": "t"},  # take over; no key held for steps 13..14: hold
        {"step": 14, "key": "up", "action": "down"}, {"step": 16, "key": "up", "action": "up"},  # steps 15, 16 move
        {"step": 2, "episode": 2, "screenshot": "held-across.png"},
        {"step": 4, "episode": 2, "key": "h"}])  # the episode ended at 20; hand back in episode 2
    cfg = _cfg(script)
    counters, statuses = run_in_process_block(cfg, tmp_path, [("a0", tmp_path / "a0", 60, 0)])
    first, second = _episodes(tmp_path / "a0" / "episodes")[:2]
    steps1, steps2 = first[STEP_TOPIC], second[STEP_TOPIC]
    by_step = {s["step"]: s for s in steps1}
    assert [s["step"] for s in steps1 if s["intervened"]] == [15, 16]  # only the steps a key moved the cell
    assert [s["step"] for s in steps1 if s["authority"] == "hold"] == [13, 14, 17, 18, 19, 20]
    assert all(by_step[t]["sent"] == [0.0, 0.0, 0.0, 0.0] for t in (13, 14, 17))  # held still
    kinds1 = [e["kind"] for e in first[AUTHORITY_TOPIC]]
    assert kinds1[-1] == "takeover_continues" and "handback_approval" not in kinds1  # never ended silently
    # episode 2 starts under the person's authority until the handback
    assert [s["authority"] for s in steps2[:4]] == ["hold"] * 4 and steps2[4]["authority"] == "policy"
    kinds2 = [e["kind"] for e in second[AUTHORITY_TOPIC]]
    assert kinds2 == ["handback_request", "handback_approval"]
    st = statuses[0]
    assert st["operator"]["takeovers"] == 1 and st["operator"]["takeovers_across_episodes"] == 1
    assert st["operator"].get("silent_releases", 0) == 0  # a person holding still is not a silent operator
    # the charge covers the whole takeover, both episodes: 8 steps in episode 1, 4 in episode 2
    assert st["human_charges"]["intervention_actor"] == pytest.approx(12 * 0.1 + cfg.operator.takeover_overhead_s)
    # replay holds exactly the two moved steps as interventions (holds are out of replay)
    segs = [stnp.load_file(str(p)) for p in sorted((tmp_path / "learner" / "replay").glob("seg-*.safetensors"))]
    flagged = sorted((int(e), int(s)) for seg in segs for s, e, i in zip(seg["step"], seg["episode"], seg["intervened"])
                     if i)
    assert flagged == [(1, 15), (1, 16)] and counters["intervened"] == 2
    img = _png(tmp_path / "operators" / "a0" / "screens" / "held-across.png")
    banner = img[5:40, 5:600]
    assert _near(banner, AUTHORITY_COLORS["operator"]) > 0.5 * banner.size / 3  # still the person's, in episode 2
    assert _near(img[300:600, 628:1000], NOTICE, tol=10) > 30  # "episode 1 ended: you still hold the cell"


@pytest.mark.parametrize("credential", [False, True])
def test_the_estop_clears_from_the_window_only_for_the_safety_operator(tmp_path, display, credential):
    script = _script(tmp_path, [{"step": 5, "key": "space"}, {"step": -1, "episode": 2, "key": "c"},
                                {"t": 3.0, "screenshot": "estop.png"}])
    cfg = _cfg(script, f"operator.safety_credential={'true' if credential else 'false'}",
               "operator.safety_owner=Ana (cell safety)", "operator.person=Ben", "operator.estop_wait_s=4.0")
    _, statuses = run_in_process_block(cfg, tmp_path, [("a0", tmp_path / "a0", 40, 0)])
    st, op = statuses[0], run_in_process_block.operators[0]
    if credential:
        assert st["episodes"] >= 2 and st["operator"]["estops"] == 1  # cleared; the block went on
        assert op["refused_here"] == {}
        return
    assert st["episodes"] == 1  # never cleared: the actor halted when the wait ran out
    assert op["refused_here"] == {"refused_estop_clear": 1}
    assert op["refusals_shown"] == ["C refused: only the safety operator (Ana (cell safety)) clears an E-stop; "
                                    "this window is Ben (operator.person)"]
    img = _png(tmp_path / "operators" / "a0" / "screens" / "estop.png")
    assert _near(img[300:600, 628:1000], NOTICE, tol=10) > 30  # the refusal, in words, on screen
    side = min((620 - 36) // 2, 600 - 54 - 70)
    cam = img[54 + 12 + 10:54 + 12 + side - 10, 22:12 + side - 10]
    assert len(np.unique(cam.reshape(-1, 3), axis=0)) > 200  # the cameras still show the cell under the E-stop


def test_the_card_names_who_clears_an_estop(tmp_path):
    from hil.app import stages
    from hil.budgets.card import DEFAULT_CARD, load_card

    owner = load_card(DEFAULT_CARD).owners.safety
    for person, credential in ((owner, True), ("someone else", False), ("", False)):
        cfg = load_config(overrides=[f'operator.person="{person}"'])
        s = stages.freeze_card(stages.BlockState(cfg, tmp_path / f"run-{credential}-{len(person)}", DEFAULT_CARD,
                                                 echo=lambda *a: None))
        assert s.cfg.operator.safety_owner == owner
        assert s.cfg.operator.safety_credential is credential, person


def test_a_person_window_runs_the_cell_at_its_control_rate():
    cfg = load_config(overrides=["operator.mode=teleop"])
    assert cfg.operator.lockstep and not cfg.operator.in_lockstep  # lockstep is for scripts
    assert load_config(overrides=["operator.mode=stub"]).operator.in_lockstep
    assert not replace(cfg.operator, mode="scripted", lockstep=False).in_lockstep


def test_a_person_takes_over_a_stock_env_with_a_key_map_generated_from_its_action_space(tmp_path, display):
    import hiltest_envs  # noqa: F401 - registers the env in this process

    from hil.operator.teleop import key_map, key_map_lines

    assert key_map_lines(2) == ["a0 Left/Right   a1 Down/Up"]
    assert [m + "/" + p for _, m, p in key_map(6)][4:] == ["1/2", "3/4"]  # past the cell's four: digit pairs
    with pytest.raises(ValueError, match="at most 12"):
        key_map(13)
    script = _script(tmp_path, [
        {"step": 3, "key": "t"}, {"step": 3, "key": "right", "action": "down"},
        {"step": 8, "key": "right", "action": "up"}, {"step": 8, "key": "up", "action": "down"},
        {"step": 10, "key": "up", "action": "up"}, {"step": 6, "screenshot": "stock.png"}, {"step": 12, "key": "h"}])
    cfg = load_config(overrides=[
        "actor.env_id=hiltest_envs:hiltest/ReachDict-v0", "actor.env_kwargs.radius=0.001", "actor.success_from=succeed",
        "actor.mode=policy", "learner.warmup_transitions=50", "learner.utd=1", "learner.batch_size=32",
        "learner.hidden=[32, 32]", "operator.mode=stub", f"operator.script={script}", "operator.window=true"])
    counters, statuses = run_in_process_block(cfg, tmp_path, [("a0", tmp_path / "a0", 40, 0)])
    steps = read_topics(sorted((tmp_path / "a0" / "episodes").glob("*.mcap"))[0])[STEP_TOPIC]
    by_step = {s["step"]: s for s in steps}
    assert [s["step"] for s in steps if s["intervened"]] == [4, 5, 6, 7, 8, 9, 10]
    assert all(by_step[t]["proposal"] == [0.5, 0.0] for t in range(4, 9))  # Right: a0 up by teleop_speed
    assert all(by_step[t]["proposal"] == [0.0, 0.5] for t in (9, 10))  # Up: a1
    for t in range(4, 9):  # the env moved as told: 0.5 of its ±0.3 action range, 0.15 a step in x
        assert by_step[t]["next_obs"][0] - by_step[t]["obs"][0] == pytest.approx(0.15, abs=1e-5)
    assert [by_step[t]["authority"] for t in (11, 12, 13)] == ["hold", "hold", "policy"]
    assert counters["intervened"] == 7
    img = _png(tmp_path / "operators" / "a0" / "screens" / "stock.png")
    assert img.shape == (600, 1000, 3)
    bars = img[130:260, 628:900]  # where the cell's force trace would be: the action bars, one pair per dim
    assert _near(bars, (255, 160, 40), tol=20) > 100 and _near(bars, (240, 240, 240), tol=10) > 100


@pytest.mark.slow
def test_on_a_signed_block_the_cards_safety_owner_clears_the_estop_from_their_window(tmp_path):
    """`hil block run` over the signed zenoh bus: operator.person names the card's safety owner,
    so the launcher hands that window the safety credential, and its C clears the E-stop."""
    import os
    import subprocess
    import sys

    from hil.budgets.card import load_card
    from test_recovery import SETS, _card

    card = _card(tmp_path)
    owner = load_card(card).owners.safety
    script = _script(tmp_path, [{"step": 5, "key": "space"}, {"step": -1, "episode": 2, "key": "c"}])
    sets = [*SETS, "block.actors=1", "block.total_env_steps=300", "operator.mode=stub", f"operator.script={script}",
            f'operator.person="{owner}"', "operator.window=false", "operator.estop_wait_s=20.0"]
    out = tmp_path / "block"
    r = subprocess.run([sys.executable, "-m", "hil.app.cli", "block", "run", "--out", str(out), "--card", str(card),
                        *[x for s in sets for x in ("--set", s)]], capture_output=True, text=True, timeout=900,
                       env={**os.environ, "PYTHONSAFEPATH": "1"})
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert f"operator.person '{owner}' is the card's safety owner" in r.stdout
    issued = json.loads((out / "keys" / "issued.json").read_text())
    assert issued["operator a0"] == ["safety:a0"]  # the safety operator's credential, by name
    events = [e for f in sorted((out / "actors" / "a0" / "episodes").glob("*.mcap"))
              for e in read_topics(f).get(AUTHORITY_TOPIC, [])]
    kinds = [(e["kind"], e["role"]) for e in events if e["kind"] in ("estop", "estop_clear")]
    assert kinds == [("estop", "safety_operator"), ("estop_clear", "safety_operator")]
    status = json.loads((out / "operators" / "a0" / "status.json").read_text())
    assert status["refused_here"] == {} and not status["bus_refused"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["transitions"]["received_deduplicated"] == 300  # cleared: the block ran to its end
