import numpy as np
import pytest

from hil.cell.randomization import PHYSICAL_PARAMS, load_manifest
from hil.config import DEFAULT_CONFIG_DIR, ConfigError


def _draw(manifest, sampling, n=400, slice_name="nominal"):
    rng = np.random.default_rng(0)
    return [manifest.sample(rng, slice_name, sampling, (0.55, 0.0), (0.0, 0.0, 0.0)) for _ in range(n)]


def test_nominal_sampling_stays_in_training_band():
    m = load_manifest()
    draws = _draw(m, "nominal")
    field = {"friction": "friction", "actuator_delay": "actuator_delay_ms", "peg_compliance": "peg_compliance",
             "camera_latency": "camera_latency_ms", "mass": "mass", "contact_stiffness": "contact_stiffness"}
    for name in PHYSICAL_PARAMS:
        lo, hi = m.params[name].band
        values = np.array([getattr(p, field[name]) for p in draws])
        assert values.min() >= lo and values.max() <= hi, name
        assert values.std() > 0, name


def test_stress_sampling_uses_held_out_range():
    m = load_manifest()
    draws = _draw(m, "stress")
    lo, hi = m.params["mass"].stress
    masses = np.array([p.mass for p in draws])
    assert masses.min() >= lo and masses.max() <= hi
    assert masses.min() > m.params["mass"].band[1]  # held out: never seen in training


def test_correlation_is_applied():
    m = load_manifest()
    draws = _draw(m, "nominal", n=2000)
    f = np.array([p.friction for p in draws])
    k = np.array([p.contact_stiffness for p in draws])
    rho = np.corrcoef(f, k)[0, 1]
    assert 0.2 < rho < 0.6


def test_slices_select_clearance_bins():
    m = load_manifest()
    assert _draw(m, "nominal", 1, "tight-offset")[0].clearance == pytest.approx(0.0005)
    assert _draw(m, "nominal", 1, "loose")[0].clearance == pytest.approx(0.002)
    with pytest.raises(ConfigError, match="unknown slice"):
        m.slice("nope")


def test_stress_range_inside_band_is_rejected(tmp_path):
    text = (DEFAULT_CONFIG_DIR / "randomization.toml").read_text()
    bad = text.replace("stress = [0.18, 0.30]", "stress = [0.09, 0.11]")
    p = tmp_path / "bad.toml"
    p.write_text(bad)
    with pytest.raises(ConfigError, match="must reach outside the training band"):
        load_manifest(p)
