import json
import os
import subprocess
import sys

import pytest


def _hil(*args, timeout=300):
    env = {**os.environ, "PYTHONSAFEPATH": "1"}  # the repo root's operator/ must not shadow the stdlib
    return subprocess.run([sys.executable, "-m", "hil.app.cli", *args], capture_output=True, text=True, timeout=timeout,
                          env=env)


# Every subcommand, with flags its --help must explain.
SUBCOMMANDS = {
    ("block", "run"): ("--card", "--out", "--set", "--viz"), ("report",): ("--viz",),
    ("demos", "record"): ("--episodes", "--out", "--seed", "--keep-failures"), ("bc", "train"): ("--demos", "--epochs"),
    ("eval",): ("--slices", "--episodes", "--json"), ("cell", "check"): ("--episodes", "--json", "--slices", "--set"),
    ("cell", "slices"): ("--config",), ("reward", "collect"): ("--out", "--slices"),
    ("reward", "train"): ("--data", "--out", "--exclude", "--shift-px", "--jitter", "--inputs"), ("reward", "challenge"): ("--episodes", "--set-file"),
    ("arm", "run"): ("--run", "--out", "--card", "--seed", "--set"), ("actor",): ("--id", "--steps", "--seed"), ("learner",): ("--out",), ("operator",): ("--mode", "--actor", "--script"),
    ("card", "sign"): ("--owner", "--key", "--demo"), ("card", "verify"): (), ("card", "keygen"): ("--owner", "--name"),
    ("card", "history"): (), ("trial", "review"): ("--owner", "--key", "--demo"), ("export", "lerobot"): (),
    ("vision", "pretrain"): ("--out", "--frames", "--episodes", "--epochs", "--keypoints", "--pooled", "--shift-px"),
    ("vision", "show"): (),
}


def test_help_names_every_subcommand_and_each_explains_its_flags(capsys):
    from hil.app.cli import build_parser, main

    top = _hil("--help").stdout  # the installed entry point, in a process of its own
    parser_commands = set(build_parser()._subparsers._group_actions[0].choices)
    assert parser_commands == {words[0] for words in SUBCOMMANDS}  # a new subcommand must be listed here
    for words, flags in SUBCOMMANDS.items():  # each subcommand's help in this process (0.4 s a process)
        assert " ".join(words) in top, words
        with pytest.raises(SystemExit) as done:
            main([*words, "--help"])
        out = capsys.readouterr().out
        assert done.value.code == 0, (words, out)
        for flag in flags:
            assert flag in out, (words, flag)
        assert "%%" not in out, words  # a description is printed as written, not %-formatted
        sub = build_parser()._subparsers._group_actions[0].choices[words[0]]
        if len(words) > 1:
            sub = sub._subparsers._group_actions[0].choices[words[1]]
        assert sub.add_help is False or sub.description, f"`hil {' '.join(words)}` has no description"


def test_help_and_the_card_commands_start_without_torch():
    """Building the parser imported torch and MuJoCo for two defaults: 2 s for every `hil` call,
    `--help` and `card verify` included. Only the commands that need torch may load it."""
    probe = ("import sys\nfrom hil.app.cli import main\n"
             "try:\n    main(sys.argv[1:])\nexcept SystemExit:\n    pass\n"
             "print('heavy:', sorted(m for m in ('torch', 'mujoco') if m in sys.modules))\n")
    env = {**os.environ, "PYTHONSAFEPATH": "1"}
    from hil.budgets.card import DEFAULT_CARD

    def heavy(*args):
        r = subprocess.run([sys.executable, "-c", probe, *args], capture_output=True, text=True, env=env, timeout=120)
        assert "heavy:" in r.stdout, (args, r.stdout[-300:], r.stderr[-600:])
        return r.stdout.rsplit("heavy:", 1)[1].strip()

    assert heavy("--help") == "[]" and heavy("block", "run", "--help") == "[]"
    assert "torch" not in heavy("card", "verify", str(DEFAULT_CARD))
    assert "torch" in heavy("bc", "train", "--demos", "/nonexistent", "--out", "/nonexistent/x")  # the probe sees it


@pytest.mark.slow
def test_cell_check_passes_and_writes_json(tmp_path):
    path = tmp_path / "check.json"
    r = _hil("cell", "check", "--episodes", "40", "--json", str(path))
    assert r.returncode == 0, r.stdout + r.stderr
    data = json.loads(path.read_text())
    assert data["ok"] is True
    names = {c["name"] for c in data["checks"]}
    assert {"env_checker", "determinism", "tracking", "nominal_success", "failure_slice_gap"} <= names
    rates = {s["slice"]: s["rate"] for s in data["slices"]}
    assert rates["nominal"] > rates["tight-offset"]


def test_cell_check_fails_when_a_check_fails(tmp_path):
    r = _hil("cell", "check", "--episodes", "2", "--slices", "nominal", "--min-nominal-success", "1.01")
    assert r.returncode == 1
    assert "[FAIL] nominal_success" in r.stdout


def test_bad_slice_is_a_clear_error():
    r = _hil("cell", "check", "--slices", "nope")
    assert r.returncode == 2 and "unknown slice 'nope'" in r.stderr


def test_slices_lists_the_manifest():
    r = _hil("cell", "slices")
    assert r.returncode == 0 and "tight-offset" in r.stdout and "friction" in r.stdout


def test_subpackages_import_and_stdlib_operator_is_not_shadowed():
    from pathlib import Path

    import hil

    root = Path(hil.__file__).resolve().parent.parent
    code = "import hil.operator, hil.actors, hil.budgets, operator; assert operator.eq(1, 1); print(hil.operator.__name__)"
    r = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True,
                       env={**os.environ, "PYTHONSAFEPATH": "1"})
    assert r.returncode == 0 and "hil.operator" in r.stdout, r.stderr


def test_operator_help_lists_the_teleop_keys(capsys):
    import pytest

    from hil.app.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["operator", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for key in ("takeover", "handback", "E-stop", "clear E-stop", "scripted", "stub"):
        assert key in out


def test_a_set_that_contradicts_the_card_is_refused_in_one_line_naming_both(tmp_path):
    gym_card = "budgets/cards/gym.toml"
    for sets, card, named in ((["cell.slice=nominal"], None, ("cell.slice='nominal'", "'tight-offset'")),
                              (["actor.env_id=InvertedPendulum-v5"], gym_card,
                               ("actor.env_id='InvertedPendulum-v5'", "'Pendulum-v1'"))):
        out = tmp_path / sets[0].split("=")[0]
        r = _hil("block", "run", "--out", str(out), *(["--card", card] if card else []),
                 *[x for s in sets for x in ("--set", s)], "--set", "block.eval_episodes=200")
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 1 and len(lines) == 1, r.stderr[-2000:]
        assert "contradicts card" in lines[0] and all(n in lines[0] for n in named), lines[0]
        assert not out.exists()  # refused before the baseline's evaluation and before the folder


def test_block_run_takes_its_config_as_an_option_too(tmp_path):
    r = _hil("block", "run", "hil/configs/block.toml", "--config", "hil/configs/gym.toml", "--out", str(tmp_path / "b"))
    assert r.returncode == 2 and "two configs given" in r.stderr


def test_a_bad_viz_value_is_refused_before_anything_runs(tmp_path):
    r = _hil("block", "run", "--out", str(tmp_path / "b"), "--viz", "somewhere")
    assert r.returncode == 2 and "--viz takes PATH.rrd, spawn, live or live=URL" in r.stderr
    assert not (tmp_path / "b").exists()  # no block folder, no baseline evaluated
    r = _hil("report", str(tmp_path), "--viz", "live")
    assert r.returncode == 2 and "live is for a running block" in r.stderr
