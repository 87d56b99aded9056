import dataclasses

import pytest

from hil.config import CellConfig, ConfigError, HilConfig, config_hash, load_config, to_toml


def test_defaults_load_and_hash_is_stable():
    a, b = load_config(), load_config()
    assert a == b == HilConfig()
    assert config_hash(a) == config_hash(b)


def test_override_changes_value_and_hash(tmp_path):
    base = load_config()
    cfg = load_config(overrides=["cell.slice=tight-offset", "cell.controller.stiffness_pos=2500", "cell.cameras.names=['front']"])
    assert cfg.cell.slice == "tight-offset"
    assert cfg.cell.controller.stiffness_pos == 2500.0
    assert cfg.cell.cameras.names == ("front",)
    assert config_hash(cfg) != config_hash(base)


def test_toml_file_is_read(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('[cell]\nmax_episode_steps = 42\n[cell.safety]\nworkspace_lo = [0.3, -0.1, 0.0]\n')
    cfg = load_config(p)
    assert cfg.cell.max_episode_steps == 42
    assert cfg.cell.safety.workspace_lo == (0.3, -0.1, 0.0)


@pytest.mark.parametrize("override, needle", [
    (["cell.no_such_field=1"], "unknown keys"),
    (["cell.max_episode_steps=1.5"], "expected an integer"),
    (["cell.safety.workspace_lo=[1, 2]"], "expected 3 items"),
    (["cell.slice"], "key.path=value"),
])
def test_bad_config_is_a_clear_error(override, needle):
    with pytest.raises(ConfigError, match=needle):
        load_config(overrides=override)


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.toml")


def test_cell_config_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        CellConfig().slice = "x"  # type: ignore[misc]


def test_to_toml_round_trips_every_field(tmp_path):
    """A frozen block config (to_toml) loads back to the same config and hash, overrides included."""
    cfg = load_config(overrides=["cell.slice=tight-offset", "actor.mode=residual", "learner.hidden=[64, 32]",
                                 "cell.cameras.names=['front', 'wrist']", "resets.schedule=['3:jam']",
                                 "transport.connect=['tcp/127.0.0.1:7447']", "block.baseline=bc.safetensors"])
    p = tmp_path / "frozen.toml"
    p.write_text(to_toml(cfg))
    again = load_config(p)
    assert again == cfg and config_hash(again) == config_hash(cfg)
    assert again != HilConfig()  # the overrides survived the round trip
