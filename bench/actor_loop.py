"""The actor loop's cost: `ActorLoop` (hooks, records) against the plain skill loop
(`hil.cell.rollout`: skill → Π_C → env.step) on the same seeds, interleaved rounds, in
one run. Reports steps/s of each and the ratio; with `--record`, the MCAP recorder hook
is attached (what evaluation and demo recording pay).

    python bench/actor_loop.py [--episodes 20] [--rounds 3] [--record]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import hil  # noqa: F401  (selects the GL backend before MuJoCo loads)

from hil.actors.build import make_components
from hil.actors.evaluate import recording_loop
from hil.cell import NominalSkill
from hil.cell.rollout import run_skill_episode
from hil.config import load_config


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--record", action="store_true", help="attach the MCAP recorder to the actor loop")
    args = ap.parse_args()
    cfg = load_config(overrides=["cell.slice=nominal", "actor.mode=nominal"])
    env, safety, base, slot = make_components(cfg)
    skill = NominalSkill(cfg.cell.action, cfg.cell.skill)
    best = {"plain": 0.0, "actor": 0.0}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            t0, steps = time.perf_counter(), 0
            for i in range(args.episodes):
                steps += run_skill_episode(env, skill, safety, 1000 + i).steps
            best["plain"] = max(best["plain"], steps / (time.perf_counter() - t0))
            loop = recording_loop("bench", env, cfg, safety, base, slot,
                                  Path(tmp) / f"r{r}" if args.record else None, 1000)
            t0, steps = time.perf_counter(), 0
            for i in range(args.episodes):
                steps += loop.run_episode(i + 1, 1000 + i).steps
            best["actor"] = max(best["actor"], steps / (time.perf_counter() - t0))
    env.close()
    print(f"nominal skill on 'nominal', {args.episodes} episodes × {args.rounds} interleaved rounds (best round):")
    print(f"  plain loop  {best['plain']:8.0f} steps/s")
    print(f"  ActorLoop   {best['actor']:8.0f} steps/s{' (with the MCAP recorder)' if args.record else ''}")
    print(f"  ratio actor/plain {best['actor'] / best['plain']:.2f}")


if __name__ == "__main__":
    main()
