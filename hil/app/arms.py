"""The cheaper arms of a block (`[arms]` in the card), run after training on the block's own
data (in worker processes, beside the candidate's evaluations: `start_arms`, `finish_arms`)
and scored like the RL candidate: evaluation on the baseline's seeds into DIR/eval/<arm>/
(blinded at the report), a record with its cost ledger in DIR/arms/<arm>/arm.json
(`hil.budgets.attribution` reads both).

    residual-zero  residual mode with δa = 0; its steps must equal the baseline's bit for bit
    calibration    touch probe per episode (`hil.resets.probe`); validated on training seeds
    tuning         CMA-ES over the admissible set (`hil.learner.tuning`)
    dataset        BC residual on demos + the block's corrections (`hil.learner.bc.fit_bc`)
    offline        IQL and CQL on the block's fixed replay (`hil.learner.offline`)

An arm that cannot run is recorded as failed with its reason; the others still run.
`hil arm run ROUTE --run DIR` runs one on its own.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Callable

from hil.app.console import progress
from hil.budgets.attribution import ARMS_DIR
from hil.budgets.ledger import Costs
from hil.codec import CodecError
from hil.config import ConfigError, HilConfig, to_dict

__all__ = ["ArmContext", "ArmsInFlight", "ROUTES", "run_arm", "run_arms", "start_arms", "finish_arms",
           "EVAL_SEED0"]

EVAL_SEED0 = 50_000  # the baseline's evaluation seeds (hil.actors.evaluate.evaluate's default)
_PROBE_SEED0 = 90_000  # the probe's validation seeds: training seeds, disjoint from evaluation


@dataclass(frozen=True)
class ArmContext:
    run_dir: Path  # the block's folder: config, card, demos, replay
    out: Path  # where the arm's records go (the block's folder, or another for an ad-hoc run)
    cfg: HilConfig
    card: object  # ExperimentCard
    echo: Callable[[str], None] = print
    seed: int = 0  # the route's own randomness (CMA-ES, network init)

    @property
    def period(self) -> float:
        return 1.0 / self.cfg.cell.control_hz

    def evaluate(self, name: str, run_cfg: HilConfig, policy: str = "", hooks=None):
        from hil.actors.evaluate import evaluate

        n = self.card.eval_episodes
        return evaluate(self.cfg, policy, self.card.failure_slice, n, EVAL_SEED0, self.out / "eval" / name,
                        progress(f"{name}: evaluating", lambda v: f" (successes {v[0]})"), hooks, run_cfg)

    def record(self, name: str, route: str, costs: Costs, started: float, **fields) -> dict:
        return {"name": name, "route": route, "status": "ok", "reason": "", "eval": f"eval/{name}",
                "costs": asdict(replace(costs, compute_min=(time.monotonic() - started) / 60.0)),
                "wall_s": time.monotonic() - started, **fields}


def _zero_costs() -> Costs:
    return Costs(0.0, 0.0, 0.0, 0.0, 0.0, 0)


def arm_residual_zero(ctx: ArmContext) -> list[dict]:
    from hil.records import STEP_TOPIC, read_topics

    t0 = time.monotonic()
    run_cfg = replace(ctx.cfg, actor=replace(ctx.cfg.actor, mode="residual", residual_base="nominal"))
    ctx.evaluate("residual-zero", run_cfg)
    base_dir, zero_dir = ctx.run_dir / "eval" / "baseline", ctx.out / "eval" / "residual-zero"
    compared, differ = 0, []
    for f in sorted(zero_dir.glob("*.mcap")):
        b = base_dir / f.name
        if not b.is_file():
            continue
        mine = [(s["sent"], s["next_obs"], s["success"]) for s in read_topics(f).get(STEP_TOPIC, [])]
        theirs = [(s["sent"], s["next_obs"], s["success"]) for s in read_topics(b).get(STEP_TOPIC, [])]
        compared += 1
        if mine != theirs:
            differ.append(f.name)
    details = {"episodes_compared": compared, "differing_episodes": differ[:10],
               "identical_to_baseline": compared > 0 and not differ}
    return [ctx.record("residual-zero", "residual-zero", _zero_costs(), t0, details=details)]


def arm_calibration(ctx: ArmContext) -> list[dict]:
    import gymnasium as gym
    import numpy as np

    from hil import ENV_ID
    from hil.actors.adapting import CalibrationProbe
    from hil.cell.protocol import adaptable_cell_of
    from hil.resets.probe import touch_probe
    from hil.safety import SafetyLayer

    t0 = time.monotonic()
    plan = ctx.card.arms.calibration
    cfg = replace(ctx.cfg, actor=replace(ctx.cfg.actor, mode="nominal"))
    env = gym.make(ENV_ID, config=replace(cfg.cell, slice=ctx.card.failure_slice), disable_env_checker=True)
    cell, safety = adaptable_cell_of(env), SafetyLayer(cfg.cell.safety, act_dim=4)
    show = progress("calibration: validating the probe on training seeds")
    validation = []
    try:
        for i in range(plan.validation_probes):
            obs = env.reset(seed=_PROBE_SEED0 + i)[0]
            validation.append(touch_probe(env, cell, safety, obs, plan.max_force_n, plan.max_speed_m_s))
            show(i + 1, plan.validation_probes)
    finally:
        env.close()
    failed = [r.reason for r in validation if not r.ok]
    if failed:
        raise RuntimeError(f"the probe failed {len(failed)} of {len(validation)} validation runs: {failed[0]}")
    probes: list = []

    def hooks(env, loop):
        probes.append(CalibrationProbe(loop.id, env, adaptable_cell_of(env), loop.safety, loop.events,
                                       plan.max_force_n, plan.max_speed_m_s))
        return [probes[-1]]

    ctx.evaluate("calibration", cfg, "", hooks)
    results = probes[0].results
    mean = lambda xs: float(np.mean(xs)) if xs else 0.0  # noqa: E731
    probe_s = mean([r.cell_s for r in results])
    epoch = max(1, ctx.cfg.cell.calibration_epoch_episodes)
    costs = replace(_zero_costs(), impulse_ns=sum(r.impulse_ns for r in validation),
                    probe_min=sum(r.cell_s for r in validation) / 60.0)
    details = {"error_before_mm": mean([r.error_before_mm for r in results]),
               "error_after_mm": mean([r.error_after_mm for r in results]),
               "yaw_error_before_rad": mean([r.yaw_error_before_rad for r in results]),
               "yaw_error_after_rad": mean([r.yaw_error_after_rad for r in results]),
               "probe_failures": sum(not r.ok for r in results), "probe_cell_s": probe_s,
               "probe_contacts": mean([r.contacts for r in results]), "probe_impulse_ns": mean([r.impulse_ns for r in results]),
               "probe_peak_force_n": max((r.peak_force_n for r in results), default=0.0),
               "validation_probes": len(validation), "calibration_epoch_episodes": epoch,
               "validation_error_after_mm": mean([r.error_after_mm for r in validation])}
    return [ctx.record("calibration", "calibration", costs, t0, details=details, extra_cycle_s=probe_s / epoch,
                       env_steps=sum(r.steps for r in validation))]


def arm_tuning(ctx: ArmContext) -> list[dict]:
    from hil.actors.adapting import GainSchedule
    from hil.cell.protocol import adaptable_cell_of
    from hil.cell.randomization import load_manifest
    from hil.learner.tuning import tune, tuned_config

    t0 = time.monotonic()
    plan = replace(ctx.card.arms.tuning, seed=ctx.card.arms.tuning.seed + ctx.seed)
    manifest = load_manifest(ctx.cfg.cell.manifest or None)
    bins = tuple(b for b in manifest.clearance_bins if b in manifest.slices)
    cfg = replace(ctx.cfg, actor=replace(ctx.cfg.actor, mode="nominal"))
    result = tune(cfg, plan, ctx.card.failure_slice, bins,
                  progress("tuning: CMA-ES generations", lambda v: f" (best score {v[0]:.3f})"))
    schedules: list = []

    def hooks(env, loop):
        schedules.append(GainSchedule(loop.id, adaptable_cell_of(env), loop.events, result.best, plan.params))
        return [schedules[-1]]

    ctx.evaluate("tuning", tuned_config(cfg, result.best, plan.max_force_swing_n), "", hooks)
    details = {"tuned": result.best, "best_training_score": result.best_score,
               "approved_training_score": result.nominal_score, "candidates": len(result.trials),
               "unstable_candidates": result.unstable, "clipped_candidates": result.clipped,
               "evaluation_gain_fallbacks": schedules[0].fallbacks, "search_s": result.wall_s,
               "nominal_bins": list(bins)}
    costs = replace(_zero_costs(), impulse_ns=result.impulse_ns)
    return [ctx.record("tuning", "tuning", costs, t0, details=details, env_steps=result.env_steps)]


def _losses(values: tuple) -> str:
    return " (" + ", ".join(f"{k.removeprefix('loss_')} {v:.3g}" for k, v in values[0].items()) + ")"


def _save(ctx: ArmContext, name: str, net, kind: str, metrics: dict) -> str:
    from hil.policy import save_policy

    path = ctx.out / ARMS_DIR / name / "policy.safetensors"
    save_policy(path, net, 0, {"kind": kind, "actor": to_dict(ctx.cfg.actor), "metrics": metrics})
    return str(path)


def arm_dataset(ctx: ArmContext) -> list[dict]:
    from hil.learner.bc import BCConfig, fit_bc
    from hil.learner.dataset import corrections

    t0 = time.monotonic()
    plan = ctx.card.arms.dataset
    data = corrections(ctx.run_dir, ctx.cfg)
    keep = data["demo"] | (data["intervened"] if plan.include_corrections else False)
    n_corr = int((data["intervened"] & keep).sum())
    net, metrics = fit_bc(data["obs"][keep], data["action"][keep],
                          BCConfig(hidden=ctx.cfg.learner.hidden, epochs=plan.epochs, seed=ctx.seed),
                          progress("dataset: BC residual epochs", lambda v: f" (validation MSE {v[0]:.4f})"))
    policy = _save(ctx, "dataset", net, "bc-residual", {**metrics, "corrections": n_corr})
    ctx.evaluate("dataset", ctx.cfg, policy)
    costs = replace(_zero_costs(), correction_min=n_corr * ctx.period / 60.0)
    details = {"demo_transitions": int(data["demo"].sum()), "correction_transitions": n_corr, **metrics}
    return [ctx.record("dataset", "dataset", costs, t0, policy=policy, details=details, interventions_used=n_corr)]


def arm_offline(ctx: ArmContext) -> list[dict]:
    from hil.learner.dataset import block_replay
    from hil.learner.offline import train_offline

    plan = ctx.card.arms.offline
    data = block_replay(ctx.run_dir, ctx.cfg)
    if len(data["obs"]) < plan.min_transitions:
        raise ValueError(f"the block's replay holds {len(data['obs'])} transitions, fewer than the card's "
                         f"arms.offline.min_transitions {plan.min_transitions}")
    records = []
    for method in plan.methods:
        t0, name = time.monotonic(), f"offline-{method}"
        try:
            r = train_offline(method, data, plan.steps, plan.batch_size, ctx.cfg.learner.hidden, ctx.cfg.learner.gamma,
                              seed=ctx.seed, progress=progress(f"{name}: gradient steps", _losses))
            policy = _save(ctx, name, r.net, method, {"steps": r.steps, "transitions": r.transitions,
                                                      "final_losses": r.final_losses})
            ctx.evaluate(name, ctx.cfg, policy)
        except (ValueError, RuntimeError) as exc:
            records.append(_failed(name, "offline", exc, t0))
            continue
        details = {"method": method, "steps": r.steps, "transitions": r.transitions,
                   "intervened_transitions": int(data["intervened"].sum()), "demo_transitions": int(data["demo"].sum()),
                   "final_losses": r.final_losses, "fit_s": r.wall_s, "charged": "compute only: no new interaction"}
        records.append(ctx.record(name, "offline", _zero_costs(), t0, policy=policy, details=details))
    return records


ROUTES = {"residual-zero": arm_residual_zero, "calibration": arm_calibration, "tuning": arm_tuning,
          "dataset": arm_dataset, "offline": arm_offline}


def _failed(name: str, route: str, exc: BaseException, t0: float) -> dict:
    return {"name": name, "route": route, "status": "failed", "reason": f"{type(exc).__name__}: {exc}",
            "eval": "", "costs": None, "wall_s": time.monotonic() - t0}


def run_arm(ctx: ArmContext, route: str) -> list[dict]:
    """Run one route; its records are written whether it ran or failed."""
    t0 = time.monotonic()
    ctx.echo(f"arm {route}: running ...")
    try:
        records = ROUTES[route](ctx)
    except (ValueError, RuntimeError, OSError, CodecError, ConfigError, KeyError) as exc:
        records = [_failed(route, route, exc, t0)]
    _write_records(ctx.out, records, ctx.echo)
    return records


def _write_records(out: Path, records: list[dict], echo: Callable[[str], None]) -> None:
    for rec in records:
        folder = out / ARMS_DIR / rec["name"]
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "arm.json").write_text(json.dumps(rec, indent=1, default=float))
        echo(f"arm {rec['name']}: " + (f"done in {rec['wall_s']:.0f} s" if rec["status"] == "ok"
                                      else f"FAILED — {rec['reason']}"))


def _arm_worker(run_dir: Path, cfg: HilConfig, card, seed: int, route: str) -> list[dict]:
    """One arm in a worker process (one torch thread: the workers share the cores)."""
    import torch

    torch.set_num_threads(1)
    return run_arm(ArmContext(run_dir, run_dir, cfg, card, lambda m: print(m, flush=True), seed), route)


# Submission order for the workers, longest first (bench/arms.py: offline's two fits and
# evaluations ~95 s, tuning ~30, calibration ~26, dataset ~14, residual-zero ~10), so that the
# last one to finish is a short one.
_LONGEST_FIRST = ("offline", "tuning", "calibration", "dataset", "residual-zero")


@dataclass
class ArmsInFlight:
    """Arms running in worker processes while the block's own evaluations go on (not frozen:
    it owns the pool). `finish_arms` waits for them; `abort` stops them when the block fails."""

    pool: object  # concurrent.futures.ProcessPoolExecutor
    futures: dict  # route -> Future[list[dict]]
    started: float
    torch_threads: int  # this process's, restored when the arms are done

    def abort(self) -> None:
        for process in list(getattr(self.pool, "_processes", {}).values()):
            process.terminate()  # a failed block must not wait minutes for arms nobody will read
        self.pool.shutdown(wait=False, cancel_futures=True)
        _set_torch_threads(self.torch_threads)


def _set_torch_threads(n: int) -> int:
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    return before


def _announce(s, workers: int) -> None:
    plan = s.card.arms
    s.echo(f"arms: {', '.join(plan.run)} on {s.card.failure_slice} ({s.card.eval_episodes} evaluation episodes each"
           + (f", {workers} at a time in worker processes, beside the candidate's evaluations)" if workers > 1 else ")"))


def start_arms(s):
    """The block stage after training: with `block.arm_workers` > 1, every arm the card
    pre-registers starts in worker processes on the block's data, while the main process
    selects, evaluates and stages the RL candidate; `finish_arms` collects them. Arms are
    independent (each writes its own folders), so their records are the same as in series."""
    plan = s.card.arms
    workers = min(s.cfg.block.arm_workers, len(plan.run))
    if workers <= 1:
        return s  # finish_arms runs them in series
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    _announce(s, workers)
    order = sorted(plan.run, key=lambda r: _LONGEST_FIRST.index(r) if r in _LONGEST_FIRST else len(_LONGEST_FIRST))
    pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"))
    futures = {route: pool.submit(_arm_worker, s.out, s.cfg, s.card, s.cfg.block.seed, route) for route in order}
    # One torch thread here while the workers run: with more busy threads than cores, a
    # second OpenMP thread spins waiting for a descheduled peer (evaluation ran 2-4x slower).
    return replace(s, arms_in_flight=ArmsInFlight(pool, futures, time.monotonic(), _set_torch_threads(1)))


def finish_arms(s):
    """Wait for the arms `start_arms` started (or, with one worker, run them here in series);
    a worker that died leaves a failed record, and the block goes on."""
    plan = s.card.arms
    flight = getattr(s, "arms_in_flight", None)
    if flight is None:
        if plan.run:
            _announce(s, 1)
            ctx = ArmContext(s.out, s.out, s.cfg, s.card, s.echo, s.cfg.block.seed)
            for route in plan.run:
                run_arm(ctx, route)
        return s
    try:
        for route, future in flight.futures.items():
            try:
                future.result()
            except Exception as exc:  # noqa: BLE001 - a worker that died: the arm failed, the block goes on
                _write_records(s.out, [_failed(route, route, exc, flight.started)], s.echo)
    finally:
        flight.pool.shutdown(wait=True)
        _set_torch_threads(flight.torch_threads)
    return replace(s, arms_in_flight=None)


def run_arms(s):
    """Every arm the card pre-registers, on the block's data: `start_arms` then `finish_arms`."""
    return finish_arms(start_arms(s))
