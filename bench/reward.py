"""Success-classifier inference per control step: two 64×64 cameras, one torch thread.

    python bench/reward.py CLASSIFIER [--steps 2000]

Times `ClassifierReward.probability` (what the actor calls once per step) on frames
from real cell rollouts, and beside it one env.step with both cameras rendering, so the
classifier's share of a step is visible as a ratio in the same run.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import hil  # noqa: F401
import gymnasium as gym
import numpy as np
import torch

from hil.cell import NominalSkill
from hil.config import load_config
from hil.rewards.frames import CAMERAS
from hil.rewards.runtime import ClassifierReward


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("classifier")
    ap.add_argument("--steps", type=int, default=2000)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = load_config()
    cell_cfg = replace(cfg.cell, slice="tight", cameras=replace(cfg.cell.cameras, names=CAMERAS))
    env = gym.make(hil.ENV_ID, config=cell_cfg, disable_env_checker=True)
    reward = ClassifierReward(args.classifier, cfg.reward)
    skill = NominalSkill(cfg.cell.action, cfg.cell.skill)
    obs, _ = env.reset(seed=0)
    skill.reset()
    infer, stepping = [], []
    for i in range(args.steps):
        t0 = time.perf_counter()
        obs, _, term, trunc, _ = env.step(skill.act(obs["state"]))
        t1 = time.perf_counter()
        reward.probability(obs, obs["state"])
        t2 = time.perf_counter()
        stepping.append(t1 - t0)
        infer.append(t2 - t1)
        if term or trunc:
            obs, _ = env.reset(seed=i)
            skill.reset()
    infer_ms, step_ms = np.array(infer[50:]) * 1e3, np.array(stepping[50:]) * 1e3
    print(f"classifier inference ({reward.card.inputs}), 2 cameras 64×64, 1 thread, {len(infer_ms)} steps: "
          f"p50 {np.percentile(infer_ms, 50):.3f} ms, p99 {np.percentile(infer_ms, 99):.3f} ms (goal p99 ≤ 2 ms)")
    print(f"env.step with both cameras rendering: p50 {np.percentile(step_ms, 50):.2f} ms; "
          f"classifier / step = {np.median(infer_ms) / np.median(step_ms):.2f}")


if __name__ == "__main__":
    main()
