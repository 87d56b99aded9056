"""The per-part defect (slice part-askew): each part sits askew in the gripper, drawn per
episode; the estimate cannot see it, the wrist camera and torque can, the nominal skill fails
on it and the privileged strategy (which reads the simulator's truth) does not."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from hil.cell.env import InsertionCellEnv
from hil.cell.layout import FIXTURE_ESTIMATE, STATE_DIM
from hil.cell.privileged import PrivilegedSkill
from hil.cell.randomization import load_manifest
from hil.cell.skill import NominalSkill
from hil.config import CameraConfig, CellConfig, ConfigError
from hil.records import read_episode

MANIFEST = Path(__file__).resolve().parent.parent / "hil" / "configs" / "randomization.toml"


def _manifest_without_the_part(tmp_path: Path) -> Path:
    """The packaged manifest with the part-askew slice's tolerance taken out (everything else equal)."""
    text = MANIFEST.read_text().replace('part = "askew"\n', "")
    path = tmp_path / "no-part.toml"
    path.write_text(text)
    return path


def _part_yaw(env: InsertionCellEnv, seed: int) -> float:
    """|yaw| (rad) of the part the episode of `seed` draws."""
    env.reset(seed=seed)
    return abs(env.part_offset[2])


def test_the_part_is_drawn_per_episode_from_its_seed_within_the_band():
    manifest = load_manifest(None)
    _, _, most, least, share = dict(manifest.part_tolerances)["askew"]
    env = InsertionCellEnv(CellConfig(slice="part-askew"))
    offsets = []
    for seed in range(40):
        env.reset(seed=seed)
        offsets.append(env.part_offset)
    env.reset(seed=7)
    assert env.part_offset == offsets[7]  # seeded
    yaws = np.array([o[2] for o in offsets])
    turned = yaws[yaws != 0.0]
    assert np.all((least <= np.abs(turned)) & (np.abs(turned) <= most))  # within the band, either sign
    assert (turned > 0).any() and (turned < 0).any() and len(set(turned.tolist())) == len(turned)
    assert abs(len(turned) / len(yaws) - share) < 0.25  # a share of the parts; the others sit square
    env.close()
    nominal = InsertionCellEnv(CellConfig(slice="nominal"))
    nominal.reset(seed=7)
    assert nominal.part_offset == (0.0, 0.0, 0.0)  # slices without a part tolerance hold the part exactly
    nominal.close()


def test_the_draw_comes_last_so_the_rest_of_the_episode_is_unchanged(tmp_path: Path):
    with_part = InsertionCellEnv(CellConfig(slice="part-askew"))
    without = InsertionCellEnv(CellConfig(slice="part-askew", manifest=str(_manifest_without_the_part(tmp_path))))
    for seed in [s for s in range(40) if _part_yaw(with_part, s) > 0][:2]:
        a, _ = with_part.reset(seed=seed)
        b, _ = without.reset(seed=seed)
        assert with_part.part_offset[2] != 0.0 and without.part_offset == (0.0, 0.0, 0.0)
        assert replace(with_part.params, part_offset=(0.0, 0.0, 0.0)) == without.params
        # The estimate and every state field are the gripper's: they cannot see the part.
        assert np.array_equal(a["state"], b["state"])
        assert np.array_equal(a["state"][FIXTURE_ESTIMATE], b["state"][FIXTURE_ESTIMATE])
    with_part.close()
    without.close()


def test_the_wrist_camera_sees_the_askew_part_before_contact(tmp_path: Path):
    cams = CameraConfig(names=("wrist",), height=64, width=64)
    with_part = InsertionCellEnv(CellConfig(slice="part-askew", cameras=cams))
    without = InsertionCellEnv(CellConfig(slice="part-askew", cameras=cams,
                                          manifest=str(_manifest_without_the_part(tmp_path))))
    try:
        seed = next(s for s in range(50) if _part_yaw(with_part, s) > 0.08)
        a, _ = with_part.reset(seed=seed)
        b, _ = without.reset(seed=seed)
        assert np.array_equal(a["state"], b["state"])
        differ = np.abs(a["wrist"].astype(int) - b["wrist"].astype(int)).max(-1) > 30
        assert differ.sum() > 20, "the askew part must show in the wrist image"
    finally:
        with_part.close()
        without.close()


def _episode(env: InsertionCellEnv, skill, seed: int) -> tuple[bool, float, str]:
    """(success, max |wrist torque about z| N·m, verdict reason) of one episode of `skill`."""
    obs, _ = env.reset(seed=seed)
    skill.reset()
    torque = 0.0
    for _ in range(env.cfg.max_episode_steps):
        obs, _, terminated, truncated, info = env.step(skill.act(obs["state"]))
        torque = max(torque, abs(float(obs["state"][17])))
        if terminated or truncated:
            break
    return info["is_success"], torque, info["record"].verdict.reason


def test_an_askew_part_defeats_the_nominal_skill_and_the_privileged_strategy_inserts_it():
    cfg = CellConfig(slice="part-askew")
    env = InsertionCellEnv(cfg)
    seeds = [s for s in range(60) if _part_yaw(env, s) > 0.08][:4]
    assert len(seeds) == 4
    nominal = [_episode(env, NominalSkill(cfg.action, cfg.skill), s) for s in seeds]
    privileged = [_episode(env, PrivilegedSkill(env, NominalSkill(cfg.action, cfg.skill)), s) for s in seeds]
    env.close()
    assert not any(ok for ok, _, _ in nominal), nominal
    assert all(ok for ok, _, _ in privileged), privileged
    # the defect shows in the wrist torque about z once the askew peg meets the chamfer
    assert max(t for _, t, _ in nominal) > 0.05 > max(t for _, t, _ in privileged)


def test_the_part_is_logged_with_each_episode_in_mcap(tmp_path: Path):
    from hil.actors.evaluate import evaluate
    from hil.config import load_config

    cfg = load_config(overrides=["cell.slice=part-askew"])
    evaluate(cfg, "", "part-askew", 2, seed0=500, out_dir=tmp_path / "eval")
    env = InsertionCellEnv(CellConfig(slice="part-askew"))
    for i in range(2):
        steps, episode = read_episode(tmp_path / "eval" / f"ep-{i + 1:06d}.mcap")
        env.reset(seed=500 + i)
        assert tuple(episode["params"]["part_offset"]) == env.part_offset != (0.0, 0.0, 0.0)
        assert len(steps[0]["obs"]) >= STATE_DIM
    env.close()


def test_a_slice_naming_an_undefined_tolerance_is_refused_in_one_line(tmp_path: Path):
    path = tmp_path / "bad.toml"
    path.write_text(MANIFEST.read_text().replace('part = "askew"', 'part = "wobbly"'))
    with pytest.raises(ConfigError) as err:
        load_manifest(path)
    assert "part tolerance 'wobbly' is not defined in [part_tolerance] (askew)" in str(err.value)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("field, value", [("baseline", '"privileged"'), ("run", '["calibration", "privileged"]')])
def test_a_card_naming_the_privileged_strategy_is_refused(tmp_path: Path, field: str, value: str):
    from hil.budgets.card import DEFAULT_CARD, load_card

    text = DEFAULT_CARD.read_text()
    lines = [f"{field} = {value}" if line.startswith(f"{field} =") else line for line in text.splitlines()]
    path = tmp_path / "card.toml"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ConfigError, match="privileged strategy reads the simulator's truth"):
        load_card(path)


def test_the_part_probe_measures_the_turn_and_the_calibration_hook_then_inserts_it():
    """The calibration arm's probe every cycle: two touches give the part's turn without the truth;
    the hook carries it in the estimate's yaw, and the same episode then inserts."""
    import gymnasium as gym

    from hil import ENV_ID
    from hil.actors.hooks import EpisodeStart, Events
    from hil.budgets.arms.hooks import CalibrationProbe
    from hil.budgets.arms.part_probe import part_yaw_probe
    from hil.cell.protocol import adaptable_cell_of
    from hil.safety import SafetyLayer

    cfg = CellConfig(slice="part-askew")
    env = gym.make(ENV_ID, config=cfg, disable_env_checker=True)
    cell, safety = adaptable_cell_of(env), SafetyLayer(cfg.safety, act_dim=4)
    seeds = [s for s in range(60) if _part_yaw(cell, s) > 0.08][:4]
    for seed in seeds[:2]:
        obs = env.reset(seed=seed)[0]
        r = part_yaw_probe(env, cell, safety, obs)
        assert r.ok and r.contacts == 2 and r.cell_s > 0 and r.peak_force_n < 20.0, r
        assert abs(r.measured_yaw_rad - cell.part_offset[2]) < 0.01, (r.measured_yaw_rad, cell.part_offset)
    events = Events("a0")
    hook = CalibrationProbe("a0", env, cell, safety, events, 4.0, 0.01, part_probe=True)
    for seed in seeds:
        start = hook.begin(EpisodeStart(episode=seed, seed=seed, obs=None))
        skill = NominalSkill(cfg.action, cfg.skill)
        state = start.obs["state"]
        for _ in range(cfg.max_episode_steps):
            obs, _, terminated, truncated, info = env.step(
                safety.project(skill.act(state), cell.safety_context()).sent)
            state = obs["state"]
            if terminated or truncated:
                break
        assert info["is_success"], seed  # the same parts the nominal skill alone fails on
    assert len(hook.part_results) == len(seeds) and all(r.ok for r in hook.part_results)
    assert [e.kind for e in events.log].count("part_probe") == len(seeds)
    env.close()


def test_an_engineering_route_is_named_and_costed_and_cannot_take_an_arms_name(tmp_path: Path):
    from hil.budgets.arms.table import attribution
    from hil.budgets.card import load_card
    from hil.budgets.report_md import _attribution

    path = Path(__file__).resolve().parent.parent / "budgets" / "cards" / "part-tolerance.toml"
    card = load_card(path)
    (route,) = card.arms.engineering
    base = {"rate": 0.4, "successes": 80, "episodes": 200}
    table = attribution(card, tmp_path, {}, base, None)
    (row,) = table["engineering"]
    assert row["name"] == route.name == "skill-yaw-search"
    assert row["cost"] > 0 and row["cost"] == pytest.approx(card.delta_v.human * (route.engineer_min + route.maintenance_min))
    text = "\n".join(_attribution({"attribution": table}))
    assert "Routes not run" in text and "skill-yaw-search" in text and f"cost {row['cost']:.1f}" in text
    bad = tmp_path / "card.toml"
    bad.write_text(path.read_text().replace('name = "skill-yaw-search"', 'name = "tuning"'))
    with pytest.raises(ConfigError, match="arms.engineering 'tuning': the name of a route an arm runs") as err:
        load_card(bad)
    assert "\n" not in str(err.value)
