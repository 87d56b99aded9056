"""Cost of one cell step against its raw physics, measured as a ratio in one run.

For every control step of nominal-skill episodes, time `env.step` and then time the
50 raw `mj_step`s it contains on the same model from the same pre-step state with
the same commands (a scratch MjData), interleaved so machine noise hits both alike.
Seeded episodes are identical across rounds, so each step's time is the minimum over
`--rounds` repeats (robust to a shared, noisy machine); the ratio is Σ env / Σ raw.
Prints the ratio (goal ≤ 1.3×), env steps per second, and ms per 64×64 camera frame.

    python bench/cell.py [--episodes 30] [--rounds 5] [--slices nominal,tight-offset] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import time

import hil  # noqa: F401  (first: it picks the offscreen GL backend before mujoco loads)
import gymnasium as gym
import mujoco
import numpy as np

import hil.cell  # noqa: F401  (registers the env id)
from hil.cell import ENV_ID, NominalSkill
from hil.config import CameraConfig, CellConfig


def _one_round(env, cell, skill, episodes: int) -> tuple[list[int], list[int]]:
    m = cell.model
    scratch = mujoco.MjData(m)
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    pre = np.empty(mujoco.mj_stateSize(m, spec))
    env_ns: list[int] = []
    raw_ns: list[int] = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=ep)
        skill.reset()
        done = False
        while not done:
            action = skill.act(obs["state"])
            mujoco.mj_getState(m, cell.data, pre, spec)
            t0 = time.perf_counter_ns()
            obs, _, term, trunc, _ = env.step(action)
            t1 = time.perf_counter_ns()
            # Raw physics of the same step: pre-step state with the new command in place
            # (wrap_prm and ctrl as the controller left them), 50 mj_steps in one call.
            mujoco.mj_setState(m, scratch, pre, spec)
            scratch.ctrl[:] = cell.data.ctrl
            t2 = time.perf_counter_ns()
            mujoco.mj_step(m, scratch, nstep=cell.n_substeps)
            t3 = time.perf_counter_ns()
            env_ns.append(t1 - t0)
            raw_ns.append(t3 - t2)
            done = term or trunc
    return env_ns, raw_ns


def measure_step_ratio(slice_name: str, episodes: int, rounds: int, wrapped: bool) -> dict:
    cfg = CellConfig(slice=slice_name)
    env = gym.make(ENV_ID, config=cfg) if wrapped else hil.cell.InsertionCellEnv(cfg)
    cell = env.unwrapped
    skill = NominalSkill(cfg.action, cfg.skill)
    runs = [_one_round(env, cell, skill, episodes) for _ in range(rounds)]
    env.close()
    env_min = np.min([r[0] for r in runs], axis=0)
    raw_min = np.min([r[1] for r in runs], axis=0)
    steps = env_min.size
    return {
        "slice": slice_name,
        "wrapped": wrapped,
        "steps": int(steps),
        "rounds": rounds,
        "env_step_us": float(env_min.mean() / 1e3),
        "raw_50_mj_step_us": float(raw_min.mean() / 1e3),
        "ratio": float(env_min.sum() / raw_min.sum()),
        "ratio_single_round_median": float(np.median([np.sum(r[0]) / np.sum(r[1]) for r in runs])),
        "env_steps_per_s": float(steps / (env_min.sum() / 1e9)),
    }


def measure_camera(frames: int) -> dict:
    cfg = CellConfig(cameras=CameraConfig(names=("front", "wrist")))
    env = hil.cell.InsertionCellEnv(cfg)
    env.reset(seed=0)
    renderer = mujoco.Renderer(env.model, 64, 64)
    for cam in ("front", "wrist"):  # warm up the GL context
        renderer.update_scene(env.data, camera=cam)
        renderer.render()
    t0 = time.perf_counter()
    for i in range(frames):
        renderer.update_scene(env.data, camera=("front", "wrist")[i % 2])
        renderer.render()
    per_frame = (time.perf_counter() - t0) / frames
    renderer.close()
    # Whole env step with both cameras on, for context.
    skill = NominalSkill(cfg.action, cfg.skill)
    obs, _ = env.reset(seed=1)
    t0 = time.perf_counter()
    n = 0
    for _ in range(60):
        obs, _, term, trunc, _ = env.step(skill.act(obs["state"]))
        n += 1
        if term or trunc:
            obs, _ = env.reset()
            skill.reset()
    step_with_cams = (time.perf_counter() - t0) / n
    env.close()
    return {"ms_per_64x64_frame": per_frame * 1e3, "env_step_ms_with_two_cameras": step_with_cams * 1e3,
            "shadows": "off"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--slices", default="nominal,tight-offset")
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    results = {"step": [], "camera": None}
    for name in args.slices.split(","):
        for wrapped in (False, True):
            r = measure_step_ratio(name, args.episodes, args.rounds, wrapped)
            results["step"].append(r)
            kind = "gym.make" if wrapped else "unwrapped"
            print(f"{name:<14} {kind:<10} env.step {r['env_step_us']:7.1f} us   50 raw mj_step {r['raw_50_mj_step_us']:7.1f} us"
                  f"   ratio {r['ratio']:.3f}x (one-round median {r['ratio_single_round_median']:.3f}x)"
                  f"   {r['env_steps_per_s']:6.0f} env steps/s   ({r['steps']} steps x {r['rounds']} rounds)")
    cam = measure_camera(args.frames)
    results["camera"] = cam
    print(f"camera: {cam['ms_per_64x64_frame']:.2f} ms per 64x64 frame (shadows off, MUJOCO_GL from env); "
          f"env.step with front+wrist cameras {cam['env_step_ms_with_two_cameras']:.2f} ms")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
