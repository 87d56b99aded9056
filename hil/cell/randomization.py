"""Randomization manifest (TOML) and the per-episode sampler of cell parameters.

The manifest separates what was identified (nominal, measured uncertainty) from
what we widen on purpose (synthetic extension) and from a held-out stress range.
`Manifest.sample` turns an RNG, a slice name and a sampling mode into one frozen
`CellParams`; the env applies it to the MuJoCo model at reset.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hil.config import DEFAULT_CONFIG_DIR, ConfigError

__all__ = ["ParamSpec", "SliceSpec", "Manifest", "CellParams", "PHYSICAL_PARAMS", "STRESS_FACTORS", "SAMPLINGS",
           "load_manifest"]

PHYSICAL_PARAMS = ("friction", "actuator_delay", "peg_compliance", "camera_latency", "mass", "contact_stiffness")
# One held-out stress factor at a time ("stress:<factor>" sampling): its parameters come from
# their stress range, everything else from the training distribution, so a failure there is
# that factor's. "observation_noise" adds the manifest's sensor noise to what the policy sees;
# "initial_state" widens the fixture pose by the stress scale.
STRESS_FACTORS = {"latency": ("actuator_delay", "camera_latency"), "observation_noise": (), "mass": ("mass",),
                  "friction": ("friction",), "contact_stiffness": ("contact_stiffness",),
                  "compliance": ("peg_compliance",), "initial_state": ()}
SAMPLINGS = ("nominal", "stress", *(f"stress:{f}" for f in STRESS_FACTORS))
_DISTRIBUTIONS = ("normal", "uniform", "lognormal")


@dataclass(frozen=True)
class ParamSpec:
    name: str
    nominal: float
    uncertainty: float
    extension: float
    distribution: str
    stress: tuple[float, float]
    observability: str = ""
    unit: str = ""  # printed by `hil cell slices`; "-" = dimensionless

    @property
    def band(self) -> tuple[float, float]:
        """Training band: nominal ± (uncertainty + extension), kept positive."""
        half = self.uncertainty + self.extension
        return max(self.nominal - half, 1e-9), self.nominal + half

    def from_normal(self, z: float) -> float:
        """Map a standard-normal draw onto this parameter's training distribution."""
        lo, hi = self.band
        if self.distribution == "uniform":
            u = 0.5 * (1.0 + math.erf(z / math.sqrt(2.0)))
            return lo + u * (hi - lo)
        if self.distribution == "normal":
            return float(np.clip(self.nominal + z * (hi - lo) / 4.0, lo, hi))
        # lognormal: multiplicative spread so that ±2σ spans the band
        sigma = math.log(hi / self.nominal) / 2.0
        return float(np.clip(self.nominal * math.exp(sigma * z), lo, hi))


@dataclass(frozen=True)
class SliceSpec:
    name: str
    clearance_bin: str
    calibration_level: str
    part_tolerance: str = ""  # a [part_tolerance] band: how each part sits in the gripper ("" = exactly)


@dataclass(frozen=True)
class CellParams:
    """Everything random about one episode. Units: m, rad, kg, s, ms."""

    slice: str
    sampling: str
    clearance: float
    fixture_pose: tuple[float, float, float]  # true (x, y, yaw) in world
    calibration_error: tuple[float, float, float]  # estimate minus truth
    friction: float
    actuator_delay_ms: float
    peg_compliance: float
    camera_latency_ms: float
    mass: float
    contact_stiffness: float
    # 1σ sensor noise on what the policy sees: TCP position (m), wrist force (N), torque (N·m)
    observation_noise: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # How this episode's part sits in the gripper: x, y (m) and yaw (rad) of the peg in the
    # gripper's (TCP) frame, drawn per part. No estimate or state field sees it; the wrist
    # camera does, and the wrist torque once the peg touches.
    part_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def fixture_estimate(self) -> tuple[float, float, float]:
        return tuple(p + e for p, e in zip(self.fixture_pose, self.calibration_error))  # type: ignore[return-value]


@dataclass(frozen=True)
class Manifest:
    params: dict[str, ParamSpec]
    correlations: tuple[tuple[str, str, float], ...]
    clearance_bins: dict[str, float]
    fixture_ranges: dict[str, tuple[float, float, float]]
    fixture_stress_scale: float
    calibration_levels: dict[str, tuple[float, float, float]]
    slices: dict[str, SliceSpec]
    source: str
    observation_noise: tuple[float, float, float] = (0.0005, 0.5, 0.02)  # position m, force N, torque N·m (1σ)
    # Per tolerance band: uniform half-ranges of the part's x, y (m) in the gripper, and its yaw:
    # a share of the parts sits turned by a magnitude uniform in [yaw_min, yaw] (rad, either
    # sign), the rest square: (x, y, yaw, yaw_min, share).
    part_tolerances: tuple[tuple[str, tuple[float, float, float, float, float]], ...] = ()

    def slice(self, name: str) -> SliceSpec:
        if name not in self.slices:
            raise ConfigError(f"unknown slice {name!r}; the manifest {self.source} defines {sorted(self.slices)}")
        return self.slices[name]

    def _correlated_normals(self, rng: np.random.Generator) -> dict[str, float]:
        names = list(PHYSICAL_PARAMS)
        corr = np.eye(len(names))
        for a, b, rho in self.correlations:
            i, j = names.index(a), names.index(b)
            corr[i, j] = corr[j, i] = rho
        z = np.linalg.cholesky(corr) @ rng.standard_normal(len(names))
        return dict(zip(names, z.tolist()))

    def sample_calibration_error(self, slice_name: str, rng: np.random.Generator) -> tuple[float, float, float]:
        sigma = np.asarray(self.calibration_levels[self.slice(slice_name).calibration_level])
        return tuple((rng.standard_normal(3) * sigma).tolist())  # type: ignore[return-value]

    def sample_part(self, rng: np.random.Generator, slice_name: str, sampling: str) -> tuple[float, float, float]:
        """How one part sits in the gripper: (x m, y m, yaw rad), uniform within the slice's
        part tolerance (widened by the stress scale under "stress" and "stress:initial_state"
        sampling); (0, 0, 0) and no draw for a slice without one. The env draws it from a
        stream of its own, so that every other draw of an episode is the same as without it."""
        spec = self.slice(slice_name)
        if not spec.part_tolerance:
            return (0.0, 0.0, 0.0)
        scale = self.fixture_stress_scale if sampling in ("stress", "stress:initial_state") else 1.0
        hx, hy, hyaw, yaw_min, share = dict(self.part_tolerances)[spec.part_tolerance]
        x = float(rng.uniform(-scale * hx, scale * hx)) if hx > 0 else 0.0
        y = float(rng.uniform(-scale * hy, scale * hy)) if hy > 0 else 0.0
        turned = float(rng.random()) < share  # this part slipped to a turned seat in the fingers
        magnitude = float(rng.uniform(yaw_min, hyaw)) * scale if turned and hyaw > 0 else 0.0
        yaw = magnitude if float(rng.random()) < 0.5 else -magnitude
        return (x, y, yaw)

    def sample(
        self,
        rng: np.random.Generator,
        slice_name: str,
        sampling: str,
        fixture_nominal: tuple[float, float],
        calibration_error: tuple[float, float, float],
    ) -> CellParams:
        """Draw one episode's parameters. `sampling`: "nominal" (training band), "stress" (every
        parameter from its held-out range) or "stress:<factor>" (one factor of STRESS_FACTORS)."""
        spec = self.slice(slice_name)
        noise = (0.0, 0.0, 0.0)
        if sampling == "nominal" or sampling.startswith("stress:"):
            factor = sampling.partition(":")[2]
            if factor and factor not in STRESS_FACTORS:
                raise ConfigError(f"unknown stress factor {factor!r} (one of {', '.join(STRESS_FACTORS)})")
            z = self._correlated_normals(rng)
            values = {n: self.params[n].from_normal(z[n]) for n in PHYSICAL_PARAMS}
            values.update({n: float(rng.uniform(*self.params[n].stress)) for n in STRESS_FACTORS.get(factor, ())})
            scale = self.fixture_stress_scale if factor == "initial_state" else 1.0
            noise = self.observation_noise if factor == "observation_noise" else noise
        elif sampling == "stress":
            values = {n: float(rng.uniform(*self.params[n].stress)) for n in PHYSICAL_PARAMS}
            scale = self.fixture_stress_scale
        else:
            raise ConfigError(f"sampling must be one of {', '.join(SAMPLINGS)}, got {sampling!r}")
        rx, ry, ryaw = (scale * r for r in self.fixture_ranges[spec.clearance_bin])
        pose = (
            fixture_nominal[0] + float(rng.uniform(-rx, rx)),
            fixture_nominal[1] + float(rng.uniform(-ry, ry)),
            float(rng.uniform(-ryaw, ryaw)),
        )
        return CellParams(
            slice=slice_name,
            sampling=sampling,
            clearance=self.clearance_bins[spec.clearance_bin],
            fixture_pose=pose,
            calibration_error=calibration_error,
            friction=values["friction"],
            actuator_delay_ms=values["actuator_delay"],
            peg_compliance=values["peg_compliance"],
            camera_latency_ms=values["camera_latency"],
            mass=values["mass"],
            contact_stiffness=values["contact_stiffness"],
            observation_noise=noise,
        )


def _param(name: str, raw: dict) -> ParamSpec:
    need = {"nominal", "uncertainty", "extension", "distribution", "stress"}
    missing = need - set(raw)
    if missing:
        raise ConfigError(f"manifest param {name}: missing {sorted(missing)}")
    spec = ParamSpec(
        name=name,
        nominal=float(raw["nominal"]),
        uncertainty=float(raw["uncertainty"]),
        extension=float(raw["extension"]),
        distribution=str(raw["distribution"]),
        stress=(float(raw["stress"][0]), float(raw["stress"][1])),
        observability=str(raw.get("observability", "")),
        unit=str(raw.get("unit", "")),
    )
    if spec.distribution not in _DISTRIBUTIONS:
        raise ConfigError(f"manifest param {name}: distribution must be one of {_DISTRIBUTIONS}")
    lo, hi = spec.band
    s_lo, s_hi = spec.stress
    if not s_lo < s_hi or (lo <= s_lo and s_hi <= hi):
        raise ConfigError(f"manifest param {name}: stress range {spec.stress} must reach outside the training band {spec.band}")
    return spec


def load_manifest(path: str | Path | None = None) -> Manifest:
    """Load and validate a manifest; None or "" loads the packaged default."""
    p = Path(path) if path else DEFAULT_CONFIG_DIR / "randomization.toml"
    try:
        raw = tomllib.loads(p.read_text())
    except FileNotFoundError as exc:
        raise ConfigError(f"randomization manifest not found: {p}") from exc
    params = {n: _param(n, raw.get("params", {}).get(n, {})) for n in PHYSICAL_PARAMS}
    corr = tuple((str(a), str(b), float(r)) for a, b, r in raw.get("correlations", {}).get("pairs", []))
    for a, b, r in corr:
        if a not in params or b not in params or not -1 < r < 1:
            raise ConfigError(f"manifest correlation {a}-{b} {r}: unknown parameter or |rho| >= 1")
    bins = {k: float(v) for k, v in raw["clearance_bins"].items()}
    fp = dict(raw["fixture_pose"])
    stress_scale = float(fp.pop("stress_scale", 1.0))
    ranges = {k: (float(v["x"]), float(v["y"]), float(v["yaw"])) for k, v in fp.items()}
    levels = {k: tuple(float(x) for x in v) for k, v in raw["calibration"].items()}
    parts = {k: (float(v.get("x", 0.0)), float(v.get("y", 0.0)), float(v.get("yaw", 0.0)), float(v.get("yaw_min", 0.0)),
                 float(v.get("share", 1.0))) for k, v in raw.get("part_tolerance", {}).items()}
    for k, band in parts.items():
        if not all(math.isfinite(h) and h >= 0 for h in band) or band[3] > band[2] or band[4] > 1:
            raise ConfigError(f"manifest part_tolerance {k}: x, y, yaw ≥ 0, yaw_min ≤ yaw and share in [0, 1], got "
                              f"x {band[0]}, y {band[1]}, yaw {band[2]}, yaw_min {band[3]}, share {band[4]}")
    slices = {}
    for name, s in raw.get("slices", {}).items():
        if s["clearance"] not in bins or s["calibration"] not in levels or s["clearance"] not in ranges:
            raise ConfigError(f"manifest slice {name}: unknown clearance bin or calibration level")
        part = str(s.get("part", ""))
        if part and part not in parts:
            raise ConfigError(f"manifest slice {name}: part tolerance {part!r} is not defined in [part_tolerance] "
                              f"({', '.join(sorted(parts)) or 'none defined'})")
        slices[name] = SliceSpec(name, s["clearance"], s["calibration"], part)
    on = raw.get("observation_noise", {})
    noise = (float(on.get("position_m", 0.0005)), float(on.get("force_n", 0.5)), float(on.get("torque_nm", 0.02)))
    return Manifest(params, corr, bins, ranges, stress_scale, levels, slices, str(p), noise,  # type: ignore[arg-type]
                    tuple(sorted(parts.items())))
