"""Learning efficiency on the failure slice: evaluator success against env steps and wall-clock.

Variants (each over --seeds seeds; every point of every seed is evaluated on the same
--eval-episodes seeded episodes, 700 000 onwards, so that seeds differ by training only):
  bc        the approved baseline: BC on --demos successful nominal-skill demos
  nominal   the nominal skill itself (residual zero)
  rlpd      RLPD in policy mode with the demos, a real block (`hil block run`, 1 actor + learner)
  residual  residual RLPD on the nominal skill with the demos, a real block
  sb3       Stable-Baselines3 SAC from scratch on the same env through the same Π_C (the peer;
            `pip install stable-baselines3` for this benchmark only)

    python bench/learning.py [--config CONFIG] [--variants bc,nominal,rlpd,residual,sb3] [--seeds 3] [--steps 20000]
                             [--sb3-steps 60000] [--eval-episodes 200] [--out bench-out/learning]
                             [--reuse]  (re-evaluate the blocks under --out, stopped ones too, train nothing)
                             [--milestones 12500,15000,20000]  (where each block is evaluated)

The best variant so far (0.92 at 20 k over six seeds: the nominal skill with its spiral
search and the 8 mm impedance-target clip, both defaults since the eighth session; NOTES.md),
one seed per process:
    python bench/learning.py --variants residual --first-seed 0 --seeds 1 --set learner.utd=4 \
        --set learner.policy_ema=0.002 --set learner.batch_size=256
The part-askew experiment: `--config hil/configs/part-tolerance.toml --variants nominal,residual`
(its card's failure slice, its learner sizes and `cell.skill.insert_holds_yaw`).
`--set cell.skill.search=false --set cell.controller.max_target_lag_m=0.015` gives the cell of
the earlier figures (0.86-0.87).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import hil  # noqa: F401
import numpy as np

from hil.actors.evaluate import evaluate, record_demos
from hil.config import load_config
from hil.safety import SafetyLayer

EVAL_SEED0 = 700_000  # shared by all seeds and variants; disjoint from demos (4242) and training streams


MILESTONES: list[int] = []  # --milestones: env steps at which every block is evaluated (default: fractions of --steps)


def _milestones(total: int) -> list[int]:
    return sorted(m for m in MILESTONES if m <= total) or sorted({int(total * f) for f in (0.125, 0.25, 0.5, 0.75, 1.0)})


def run_bc(cfg, demos: Path, out: Path, seeds: int, episodes: int) -> list[dict]:
    """BC per seed, evaluated on `cfg.cell.slice` (the experiment's failure slice)."""
    from hil.learner.bc import BCConfig, train_bc

    rows = []
    for s in range(seeds):
        path = out / f"bc-{s}.safetensors"
        t0 = time.time()
        train_bc(demos, path, BCConfig(seed=s))
        r = evaluate(cfg, str(path), cfg.cell.slice, episodes, seed0=EVAL_SEED0)
        rows.append({"variant": "bc", "seed": s, "env_steps": 0, "wall_s": time.time() - t0, "success": r.rate,
                     "ci95": r.ci95})
    return rows


def run_nominal(cfg, seeds: int, episodes: int) -> list[dict]:
    return [{"variant": "nominal", "seed": s, "env_steps": 0, "wall_s": 0.0,
             "success": (r := evaluate(cfg, "", cfg.cell.slice, episodes, seed0=EVAL_SEED0)).rate, "ci95": r.ci95}
            for s in range(seeds)]


def run_block_variant(variant: str, base_overrides: list[str], demos: Path, out: Path, seeds: range, steps: int,
                      episodes: int, reuse: bool = False, config: Path | None = None,
                      slice_name: str = "tight-offset", source_card: Path | None = None) -> list[dict]:
    from _cards import bench_card

    from hil.app.block import run_block
    from hil.budgets.card import DEFAULT_CARD

    mode = ["actor.mode=policy"] if variant == "rlpd" else ["actor.mode=residual", "actor.residual_base=nominal"]
    # This bench evaluates the checkpoints itself: a card with a 20-episode evaluation and
    # no checkpoint selection keeps the block's own evaluation out of the way (bench/_cards.py).
    card = bench_card(source_card or DEFAULT_CARD, out, steps)
    rows = []
    for s in seeds:
        run_dir = out / f"{variant}-{s}"
        if reuse:  # a stopped block's checkpoints are evaluated too (the milestones it reached)
            if not any((run_dir / "learner" / "checkpoints").glob("policy-*.safetensors")):
                raise SystemExit(f"--reuse: {run_dir} holds no checkpoints")
            if not (run_dir / "summary.json").exists():
                print(f"  --reuse: {run_dir} was stopped before its end: its milestones past the last "
                      f"checkpoint are that checkpoint's", flush=True)
        else:
            run_block(config, run_dir, [*base_overrides, *mode, f"block.total_env_steps={steps}", "block.actors=1",
                                      f"block.demos={demos}", f"block.seed={s}", f"learner.seed={s}",
                                      "block.select_checkpoints=1"], echo=lambda *a: None, card_path=card)
        t0 = (run_dir / "config.toml").stat().st_mtime  # frozen when the block starts
        cfg = load_config(run_dir / "config.toml")
        policies = sorted((run_dir / "learner" / "checkpoints").glob("policy-*.safetensors"))
        from hil.policy import load_policy

        info = [(p, load_policy(p)[2].get("transitions", 0), p.stat().st_mtime - t0) for p in policies]
        for m in _milestones(steps):
            candidates = [x for x in info if x[1] >= m] or info[-1:]
            path, at, wall = candidates[0]
            r = evaluate(cfg, str(path), slice_name, episodes, seed0=EVAL_SEED0)
            rows.append({"variant": variant, "seed": s, "milestone": m, "env_steps": at, "wall_s": wall,
                         "success": r.rate, "ci95": r.ci95, "reasons": r.reasons})
            print(f"  {variant} seed {s}: {at} steps, {wall:.0f} s → success {r.rate:.2f} {r.reasons}", flush=True)
    return rows


class _SafeStateEnv:
    """The cell as SB3 sees it: the state vector only, every action through the same Π_C."""

    def __new__(cls, cfg):
        import gymnasium as gym

        from hil.actors.build import make_env

        class Wrapped(gym.Wrapper):
            def __init__(self, env):
                super().__init__(env)
                self.observation_space = env.observation_space["state"]
                self.safety = SafetyLayer(cfg.cell.safety)

            def reset(self, **kw):
                obs, info = self.env.reset(**kw)
                self.safety.reset()
                self.safety.clear_stop()
                return obs["state"], info

            def step(self, action):
                p = self.safety.project(action, self.env.unwrapped.safety_context())
                if p.flags.protective_stop:
                    self.env.unwrapped.protective_stop(self.safety.stop_reason)
                obs, r, term, trunc, info = self.env.step(p.sent.astype(np.float32))
                return obs["state"], r, term, trunc, info

        return Wrapped(make_env(cfg))


def _eval_sb3(model, cfg, episodes: int, seed0: int) -> tuple[float, tuple[float, float]]:
    from hil.stats import wilson_interval

    env = _SafeStateEnv(cfg)
    k = 0
    for i in range(episodes):
        obs, _ = env.reset(seed=seed0 + i)
        done = False
        while not done:
            a, _ = model.predict(obs, deterministic=True)
            obs, _, term, trunc, info = env.step(a)
            done = term or trunc
        k += bool(info["is_success"])
    env.close()
    return k / episodes, wilson_interval(k, episodes)


def run_sb3(cfg, seeds: int, steps: int, episodes: int) -> list[dict]:
    import torch
    from stable_baselines3 import SAC

    torch.set_num_threads(1)
    rows = []
    for s in range(seeds):
        env = _SafeStateEnv(cfg)
        model = SAC("MlpPolicy", env, seed=s, verbose=0, learning_starts=1000)
        t0, done = time.time(), 0
        for m in _milestones(steps):
            model.learn(total_timesteps=m - done, reset_num_timesteps=False)
            done = m
            wall = time.time() - t0
            rate, ci = _eval_sb3(model, cfg, episodes, EVAL_SEED0)
            rows.append({"variant": "sb3", "seed": s, "milestone": m, "env_steps": m, "wall_s": wall, "success": rate,
                         "ci95": ci})
            print(f"  sb3 seed {s}: {m} steps, {wall:.0f} s → success {rate:.2f}", flush=True)
        env.close()
    return rows


def summarize(rows: list[dict]) -> list[dict]:
    table = []
    for v in dict.fromkeys(r["variant"] for r in rows):
        for step in sorted({r.get("milestone", r["env_steps"]) for r in rows if r["variant"] == v}):
            group = [r for r in rows if r["variant"] == v and r.get("milestone", r["env_steps"]) == step]
            table.append({"variant": v, "env_steps": step, "seeds": len(group),
                          "success_mean": float(np.mean([g["success"] for g in group])),
                          "success_min": float(np.min([g["success"] for g in group])),
                          "wall_s_mean": float(np.mean([g["wall_s"] for g in group]))})
    return table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", type=Path, default=None,
                    help="block config (default: built-in defaults); its card (block.card) names the failure slice")
    ap.add_argument("--variants", default="nominal,bc,residual,rlpd,sb3")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=20_000)
    ap.add_argument("--sb3-steps", type=int, default=60_000)
    ap.add_argument("--eval-episodes", type=int, default=200)
    ap.add_argument("--demos", type=int, default=20)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--out", type=Path, default=Path("bench-out/learning"))
    ap.add_argument("--reuse", action="store_true", help="re-evaluate the blocks already under --out")
    ap.add_argument("--milestones", default="",
                    help="comma-separated env steps to evaluate each block at (default: 1/8, 1/4, 1/2, 3/4 and all "
                         "of --steps); with --reuse, a budget's before and after from the same blocks")
    args = ap.parse_args()
    MILESTONES[:] = [int(x) for x in args.milestones.split(",") if x.strip()]
    args.out.mkdir(parents=True, exist_ok=True)
    from hil.budgets.card import DEFAULT_CARD, load_card

    named = load_config(args.config).block.card if args.config else ""
    source_card = Path(named) if named else DEFAULT_CARD
    slice_name = load_card(source_card).failure_slice
    base = [f"cell.slice={slice_name}", *args.overrides]
    cfg = load_config(args.config, base)
    demos = args.out / "demos"
    if not list(demos.glob("*.mcap")):
        record_demos(cfg, demos, args.demos, only_success=True, seed=4242)
    rows: list[dict] = []
    suffix = "-reeval" if args.reuse else ""  # keep the rows of the original evaluation
    for v in args.variants.split(","):
        print(f"== {v}", flush=True)
        if v == "bc":
            rows += run_bc(cfg, demos, args.out, args.seeds, args.eval_episodes)
        elif v == "nominal":
            rows += run_nominal(cfg, args.seeds, args.eval_episodes)
        elif v in ("rlpd", "residual"):
            seeds = range(args.first_seed, args.first_seed + args.seeds)
            rows += run_block_variant(v, base, demos, args.out, seeds, args.steps, args.eval_episodes, args.reuse,
                                      args.config, slice_name, source_card)
        elif v == "sb3":
            rows += run_sb3(replace(cfg), args.seeds, args.sb3_steps, args.eval_episodes)
        (args.out / f"rows{suffix}.json").write_text(json.dumps(rows, indent=2))
    table = summarize(rows)
    (args.out / f"table{suffix}.json").write_text(json.dumps(table, indent=2))
    print(f"{'variant':<10} {'env steps':>10} {'seeds':>5} {'success':>8} {'min':>6} {'wall s':>8}")
    for t in table:
        print(f"{t['variant']:<10} {t['env_steps']:>10} {t['seeds']:>5} {t['success_mean']:>8.3f} "
              f"{t['success_min']:>6.2f} {t['wall_s_mean']:>8.0f}")


if __name__ == "__main__":
    main()
