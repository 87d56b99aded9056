"""Vision blocks' costs and what the frozen encoder sees.

1. Cost per control step, in one run, alternating: env.step on state only; with the front and
   wrist cameras rendered (64 px, and 128 px); and with the encoder's views on top (the actor's
   whole image path); the ratio to state-only is the figure.
2. The learner's update at a vision block's sizes (policy input 90 floats) against the state
   block's (33), eager, the same batch and ensemble.
3. Linear probes (ridge, held out by episode) from the cached features of the first steps of each
   episode, before contact, to what the policy would need to know and the state does not hold:
   the fixture's calibration error (x, y) on tight-offset, and the part's offset in the gripper
   (x, y, yaw) on part-askew. The same probe from the 25-float state is the control (R² ≈ 0).

    python bench/vision.py [--encoder hil/configs/vision/encoder.safetensors] [--episodes 40] [--steps 300]
                           [--probes-only]  (only the probes, e.g. to compare encoders)
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import hil  # noqa: F401
import numpy as np
import torch

from hil.config import load_config

from _host import host_line

ROOT = Path(__file__).resolve().parents[1]


def _vision_config(encoder: str):
    """hil/configs/vision.toml with `encoder` in place of the shipped one (its hash not pinned)."""
    cfg = load_config(ROOT / "hil/configs/vision.toml")
    return replace(cfg, vision=replace(cfg.vision, encoder=encoder, encoder_sha256=""))


def step_costs(encoder: str, steps: int, rounds: int) -> dict[str, float]:
    """Median ms per control step of each variant, alternating rounds."""
    from hil.actors.build import make_env
    from hil.vision import ImageFeatures, load_encoder

    base = _vision_config(encoder)
    enc = load_encoder(encoder)
    variants = {}
    for name, px, encode in (("state", 0, False), ("cameras 64 px", 64, False), ("cameras 64 px + encoder", 64, True),
                             ("cameras 128 px", 128, False)):
        cams = replace(base.cell.cameras, names=("front", "wrist") if px else (), width=px or 64, height=px or 64)
        cfg = replace(base, vision=replace(base.vision, encoder=""), cell=replace(base.cell, cameras=cams, slice="nominal"))
        env = make_env(cfg)
        feats = ImageFeatures(enc, ("front", "wrist"), 64, base.vision.views, base.vision.shift_px) if encode else None
        variants[name] = (env, feats)
    times: dict[str, list[float]] = {k: [] for k in variants}
    rng = np.random.default_rng(0)
    for r in range(rounds):
        for name, (env, feats) in variants.items():
            obs, _ = env.reset(seed=100 + r)
            t0 = time.perf_counter()
            for _ in range(steps):
                obs, _, term, trunc, _ = env.step(rng.uniform(-0.3, 0.3, 4).astype(np.float32))
                if feats is not None:
                    feats.views(obs)
                if term or trunc:
                    obs, _ = env.reset()
            times[name].append((time.perf_counter() - t0) / steps * 1e3)
    for env, _ in variants.values():
        env.close()
    return {k: float(np.median(v)) for k, v in times.items()}


def update_costs(updates: int) -> dict[str, float]:
    """ms per critic update (eager, default block sizes) at the state and the vision policy input."""
    from hil.learner.rlpd import RLPDAgent

    cfg = load_config(ROOT / "hil/configs/block.toml", ["learner.compile=false"])
    out = {}
    from hil.camera_heads import CameraLayout

    heads = CameraLayout(26, 2, 32, 32)
    for name, obs_dim, layout in (("state (33)", 33, None), ("vision (90)", 90, None),
                                  ("vision (90), a learned head per camera", 90, heads)):
        agent = RLPDAgent(obs_dim, 4, cfg.learner, seed=0, camera_layout=layout)
        g = torch.Generator().manual_seed(0)
        b = 256
        batch = {"obs": torch.randn(b, obs_dim, generator=g), "action": torch.rand(b, 4, generator=g) * 2 - 1,
                 "reward": torch.randn(b, generator=g), "next_obs": torch.randn(b, obs_dim, generator=g),
                 "terminated": torch.zeros(b), "discount": torch.full((b,), 0.99)}
        agent.update(lambda: batch)
        t0 = time.perf_counter()
        for _ in range(updates):
            agent.update(lambda: batch)
        out[name] = (time.perf_counter() - t0) / (updates * cfg.learner.utd) * 1e3
    return out


def probe_rows(cfg, encoder: str, episodes: int, first_steps: int, target) -> tuple[np.ndarray, ...]:
    """(features, states, targets, episode ids) of each episode's first steps under the skill."""
    from hil.actors.build import make_env
    from hil.cell import NominalSkill
    from hil.vision import ImageFeatures, load_encoder

    env = make_env(cfg)
    feats = ImageFeatures(load_encoder(encoder), ("front", "wrist"), 64, 1, 0)
    skill = NominalSkill(cfg.cell.action, cfg.cell.skill)
    rows: dict[str, list] = {"f": [], "s": [], "y": [], "e": []}
    for e in range(episodes):
        obs, _ = env.reset(seed=900_000 + e)
        skill.reset()
        y = target(env.unwrapped.params)
        for _ in range(first_steps):
            rows["f"].append(feats.views(obs))
            rows["s"].append(obs["state"])
            rows["y"].append(y)
            rows["e"].append(e)
            obs, *_ = env.step(skill.act(obs["state"]))
    env.close()
    return tuple(np.asarray(rows[k], np.float64) for k in "fsye")


def probe_r2(x: np.ndarray, y: np.ndarray, ep: np.ndarray) -> list[float]:
    """Held-out R² per target column: ridge on standardized x, a fifth of the episodes held out."""
    from hil.learner.encoder import ridge_r2

    test = ep % 5 == 0
    mu, sd = x[~test].mean(0), x[~test].std(0) + 1e-6
    xs = (x - mu) / sd
    return [ridge_r2(xs[~test], y[~test, j], xs[test], y[test, j], ridge=1.0) for j in range(y.shape[1])]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--encoder", default=str(ROOT / "hil/configs/vision/encoder.safetensors"))
    ap.add_argument("--episodes", type=int, default=40, help="probe episodes per slice")
    ap.add_argument("--steps", type=int, default=300, help="control steps per timing round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--updates", type=int, default=100)
    ap.add_argument("--probes-only", action="store_true", help="skip the timings: only what the features carry")
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(f"{host_line()}; one torch thread; encoder {args.encoder}")
    if not args.probes_only:
        costs = step_costs(args.encoder, args.steps, args.rounds)
        for k, v in costs.items():
            print(f"  {k:<26} {v:7.2f} ms/step  ({v / costs['state']:.1f}× state)")
        for k, v in update_costs(args.updates).items():
            print(f"  critic update, {k:<12} {v:6.2f} ms (eager, batch 256, ensemble 4, 128×128)")
    vision = _vision_config(args.encoder)
    for slice_name, config, names, target in (
            ("tight-offset", vision, ("calibration error x", "y"), lambda p: p.calibration_error[:2]),
            ("part-askew", load_config(ROOT / "hil/configs/part-tolerance.toml",
                                       ['cell.cameras.names=["front", "wrist"]']),
             ("part offset x", "y", "yaw"), lambda p: p.part_offset)):
        cfg = replace(config, cell=replace(config.cell, slice=slice_name))
        f, s, y, ep = probe_rows(cfg, args.encoder, args.episodes, 5, target)
        print(f"{slice_name}: linear probe R² (held out by episode, {args.episodes} episodes × first 5 steps)")
        for j, name in enumerate(names):
            if y[:, j].std() < 1e-9:
                print(f"  {name:<22} constant on this slice: nothing to probe")
                continue
            print(f"  {name:<22} features {probe_r2(f, y, ep)[j]:+.3f}   state (control) {probe_r2(s, y, ep)[j]:+.3f}"
                  f"   (target spread {y[:, j].std() * (1000 if 'yaw' not in name else 57.3):.2f} "
                  f"{'mm' if 'yaw' not in name else 'deg'})")


if __name__ == "__main__":
    main()
