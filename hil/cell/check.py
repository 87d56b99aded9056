"""`hil cell check`: the env checker, seeded determinism, controller tracking, and the
nominal skill's success table per slice, with a pass/fail verdict for each check."""

from __future__ import annotations

import dataclasses
import math
import re
import warnings
from dataclasses import dataclass, replace

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium.utils.env_checker import check_env

from hil.cell import ENV_ID
from hil.cell.env import InsertionCellEnv, state_slice
from hil.cell.privileged import PRIVILEGED, PrivilegedSkill
from hil.cell.rollout import run_slice
from hil.cell.skill import NominalSkill
from hil.config import CameraConfig, CellConfig
from hil.safety import SafetyLayer
from hil.seeds import seed_range
from hil.stats import SuccessRow

__all__ = ["CheckResult", "check_api", "check_determinism", "check_tracking", "success_table", "snapshot"]


@dataclass(frozen=True)
class CheckResult:
    name: str
    ok: bool
    detail: str


def check_api(cfg: CellConfig) -> CheckResult:
    """gymnasium's env checker on the cell with both cameras on (so image spaces are checked too)."""
    env = InsertionCellEnv(replace(cfg, cameras=CameraConfig(names=("front", "wrist"))))
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env, skip_render_check=True)
        notes = sorted({re.sub(r"\x1b\[[0-9;]*m", "", str(w.message)).split(".")[0] for w in caught})
        return CheckResult("env_checker", True, f"passed ({len(notes)} warnings: {'; '.join(notes)[:200]})")
    except Exception as exc:  # the checker raises AssertionError/TypeError/...: report, don't die
        return CheckResult("env_checker", False, f"{type(exc).__name__}: {exc}")
    finally:
        env.close()


def snapshot(env: InsertionCellEnv, obs: dict) -> bytes:
    """Bytes of everything a seeded reset must reproduce: physics state, obs, randomized model fields."""
    m, d = env.model, env.data
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, state, spec)
    parts = [state.tobytes(), *(obs[k].tobytes() for k in sorted(obs))]
    for name in ("geom_pos", "geom_size", "geom_friction", "geom_solref", "body_pos", "body_quat", "body_mass",
                 "body_gravcomp", "wrap_prm", "qpos_spring"):
        parts.append(getattr(m, name).tobytes())
    parts.append(repr(dataclasses.astuple(env.params)).encode())
    return b"".join(parts)


def check_determinism(cfg: CellConfig, seed: int = 1234) -> CheckResult:
    """reset(seed) gives a bitwise-identical state in a fresh env and after other episodes ran."""
    fresh = InsertionCellEnv(cfg)
    used = InsertionCellEnv(cfg)
    try:
        reference = snapshot(fresh, fresh.reset(seed=seed)[0])
        rng = np.random.default_rng(0)
        for other in (7, 99):  # dirty the second env: other seeds, unseeded resets, random actions
            used.reset(seed=other)
            for _ in range(15):
                used.step(rng.uniform(-1, 1, 4).astype(np.float32))
            used.reset()
        again = snapshot(used, used.reset(seed=seed)[0])
        step_a = fresh.step(np.full(4, 0.3, np.float32))[0]["state"].tobytes()
        step_b = used.step(np.full(4, 0.3, np.float32))[0]["state"].tobytes()
        ok = reference == again and step_a == step_b
        return CheckResult("determinism", ok, "seeded reset and first step bitwise identical" if ok
                           else "seeded reset differs after other episodes ran")
    finally:
        fresh.close()
        used.close()


def check_tracking(cfg: CellConfig, tolerance_m: float = 0.001, tolerance_rad: float = 0.01) -> CheckResult:
    """Command a 4 cm, 0.1 rad move through the action interface; the TCP must settle within tolerance."""
    env = InsertionCellEnv(replace(cfg, max_episode_steps=1000))
    try:
        obs, _ = env.reset(seed=3)
        pos = state_slice("tcp_pos")
        goal = obs["state"][pos].astype(float) + np.array([0.03, -0.02, 0.015])
        yaw_goal = float(obs["state"][state_slice("tcp_rotvec")][2]) + 0.1
        s_pos, s_yaw = cfg.action.scale_pos_m, cfg.action.scale_yaw_rad
        for _ in range(40):
            s = obs["state"]
            # Half the remaining error per step: a gentle outer loop that also settles under stress delays.
            a = 0.5 * np.concatenate([(goal - s[pos]) / s_pos, [(yaw_goal - s[state_slice("tcp_rotvec")][2]) / s_yaw]])
            obs, *_ = env.step(np.clip(a, -1, 1).astype(np.float32))
        s = obs["state"]
        err = float(np.linalg.norm(goal - s[pos]))
        yaw_err = abs(yaw_goal - float(s[state_slice("tcp_rotvec")][2]))
        ok = err < tolerance_m and yaw_err < tolerance_rad
        return CheckResult("tracking", ok, f"position error {err * 1000:.3f} mm (< {tolerance_m * 1000:g}), "
                                           f"yaw error {yaw_err:.4f} rad (< {tolerance_rad:g})")
    finally:
        env.close()


def success_table(cfg: CellConfig, slices: list[str], episodes: int, seed0: int = seed_range("cell-check").start,
                  progress=None, privileged: bool = False) -> list[SuccessRow]:
    """The nominal skill (through Π_C) on each slice, over `episodes` seeded episodes; with
    `privileged`, the skill told the part's true pose in the gripper (hil.cell.privileged),
    which only proves a slice solvable."""
    results = []
    for name in slices:
        env = gym.make(ENV_ID, config=replace(cfg, slice=name), disable_env_checker=True)
        try:
            skill = NominalSkill(cfg.action, cfg.skill)
            if privileged:
                skill = PrivilegedSkill(env.unwrapped, skill)
            safety = SafetyLayer(cfg.safety)
            cb = (lambda i, n, k, name=name: progress(name, i, n, k)) if progress else None
            row = run_slice(env, skill, safety, range(seed0, seed0 + episodes), cb)
            results.append(replace(row, policy=f"{PRIVILEGED} strategy ({cfg.sampling} sampling)") if privileged
                           else row)
        finally:
            env.close()
    return results


def binomial_gap_ok(a: SuccessRow, b: SuccessRow) -> bool:
    """True when slice a's success is above slice b's with non-overlapping 95 % intervals."""
    return a.ci95[0] > b.ci95[1] and not math.isnan(a.rate)
