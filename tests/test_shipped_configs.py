"""Every block config the repository ships loads, and what it names holds: its card loads and is
signed by every owner it names, its image encoder is the file its sha256 pins."""

from pathlib import Path

import pytest

from hil.app.block import configured_card
from hil.budgets.card import load_card, signature_problems
from hil.config import load_config
from hil.vision import load_encoder

CONFIGS = sorted(p for p in (Path(__file__).resolve().parents[1] / "hil" / "configs").glob("*.toml")
                 if p.name != "randomization.toml")  # the manifest is not a block config


def test_every_block_config_is_shipped_here():
    assert {"block.toml", "act.toml", "part-tolerance.toml", "vision.toml", "vision-part.toml"} <= {p.name for p in CONFIGS}


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_a_shipped_config_loads_and_what_it_names_holds(path, monkeypatch):
    monkeypatch.chdir(Path(__file__).resolve().parents[1])  # configs name files from the repository root
    cfg = load_config(path)
    card = load_card(configured_card(cfg.block.card))
    assert signature_problems(card) == [], path.name
    if cfg.vision.enabled:
        enc = load_encoder(cfg.vision.encoder, cfg.vision.encoder_sha256)  # refuses another file
        assert enc.sha256 == cfg.vision.encoder_sha256 and enc.net.features > 0
