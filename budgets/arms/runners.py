"""How each route of `hil.budgets.arms.routes.ROUTES` runs on a block's data, evaluated like
the RL candidate: unassisted on the baseline's evaluation seeds into OUT/eval/<arm>/ (scored
blinded at the report), watched by the seeded person on the first of them into
OUT/eval-supervised/<arm>/, with its record in OUT/arms/<arm>/arm.json: route, status, its
own costs, the data sources it used, and the inputs of its competence check
(`hil.budgets.arms.competence`), whose own evaluations go under OUT/arms/<arm>/.

An arm that cannot run is recorded as failed with its reason; the others still run.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Callable

import numpy as np

from hil.budgets.arms.agreement import observation_agreement
from hil.budgets.arms.context import (ARMS_DIR, ArmContext, dataset_sources, load_arm_data, save_arm_policy,
                                      zero_costs)
from hil.budgets.arms.routes import ROUTES
from hil.codec import CodecError
from hil.config import ConfigError
from hil.seeds import seed_range

__all__ = ["ArmContext", "RUNNERS", "ARMS_DIR", "run_arm", "failed_record", "record_line", "write_records",
           "observation_agreement"]

def arm_residual_zero(ctx: ArmContext) -> list[dict]:
    from hil.records import STEP_TOPIC, read_topics

    t0 = time.monotonic()
    run_cfg = replace(ctx.cfg, actor=replace(ctx.cfg.actor, mode="residual"))  # over the block's base
    ctx.evaluate("residual-zero", run_cfg)
    base_dir, zero_dir = ctx.run_dir / "eval" / "baseline", ctx.out / "eval" / "residual-zero"
    compared, differ, timing = 0, [], []
    for f in sorted(zero_dir.glob("*.mcap")):
        b = base_dir / f.name
        if not b.is_file():
            continue
        ours, base = read_topics(f).get(STEP_TOPIC, []), read_topics(b).get(STEP_TOPIC, [])
        if any("rejected_stale" in s["projection_flags"] for s in ours + base):
            timing.append(f.name)  # Π_C held a late action on one side: the host's timing, not the policy
            continue
        compared += 1
        if [(s["sent"], s["next_obs"], s["success"]) for s in ours] != [(s["sent"], s["next_obs"], s["success"])
                                                                        for s in base]:
            differ.append(f.name)
    details = {"episodes_compared": compared, "differing_episodes": differ[:10], "differing": len(differ),
               "excluded_for_timing": timing[:10], "excluded": len(timing),
               "identical_to_baseline": compared > 0 and not differ and compared >= len(timing)}
    return [ctx.record("residual-zero", "residual-zero", zero_costs(), t0, details=details, sources=[])]


def arm_calibration(ctx: ArmContext) -> list[dict]:
    import gymnasium as gym

    from hil import ENV_ID
    from hil.budgets.arms.hooks import CalibrationProbe
    from hil.budgets.arms.part_probe import part_yaw_probe
    from hil.budgets.arms.probe import touch_probe
    from hil.cell.protocol import adaptable_cell_of
    from hil.safety import SafetyLayer

    t0 = time.monotonic()
    plan = ctx.card.arms.calibration
    cfg = replace(ctx.cfg, actor=replace(ctx.cfg.actor, mode="nominal"))
    env = gym.make(ENV_ID, config=replace(cfg.cell, slice=ctx.card.failure_slice), disable_env_checker=True)
    cell, safety = adaptable_cell_of(env), SafetyLayer(cfg.cell.safety, act_dim=4)
    show = ctx.progress("calibration: validating the probe on training seeds")
    validation, part_validation = [], []
    try:
        for i in range(plan.validation_probes):
            cell.recalibrate((0.0, 0.0, 0.0))
            obs = env.reset(seed=seed_range("probe").seed(i))[0]
            validation.append(touch_probe(env, cell, safety, obs, plan.max_force_n, plan.max_speed_m_s))
            if plan.part_probe:
                obs = env.reset(seed=seed_range("probe").seed(i))[0]
                part_validation.append(part_yaw_probe(env, cell, safety, obs, plan.max_force_n, plan.max_speed_m_s))
            show(i + 1, plan.validation_probes)
    finally:
        env.close()
    failed = [r.reason for r in validation + part_validation if not r.ok]
    if failed:
        raise RuntimeError(f"the probe failed {len(failed)} of {len(validation) + len(part_validation)} "
                           f"validation runs: {failed[0]}")
    probes: list = []

    def hooks(env, loop):
        probes.append(CalibrationProbe(loop.id, env, adaptable_cell_of(env), loop.safety, loop.events,
                                       plan.max_force_n, plan.max_speed_m_s, plan.part_probe))
        return [probes[-1]]

    ctx.evaluate("calibration", cfg, "", hooks)
    results, parts = probes[0].results, probes[0].part_results
    mean = lambda xs: float(np.mean(xs)) if xs else 0.0  # noqa: E731
    probe_s = mean([r.cell_s for r in results])
    part_s = mean([r.cell_s for r in parts])  # every cycle, so all of it is ΔT
    epoch = max(1, ctx.cfg.cell.calibration_epoch_episodes)
    costs = replace(zero_costs(), impulse_ns=sum(r.impulse_ns for r in validation + part_validation),
                    cell_min=sum(r.cell_s for r in validation + part_validation) / 60.0)
    details = {"error_before_mm": mean([r.error_before_mm for r in results]),
               "error_after_mm": mean([r.error_after_mm for r in results]),
               "yaw_error_before_rad": mean([r.yaw_error_before_rad for r in results]),
               "yaw_error_after_rad": mean([r.yaw_error_after_rad for r in results]),
               "probe_failures": sum(not r.ok for r in results), "probe_cell_s": probe_s,
               "probe_contacts": mean([r.contacts for r in results]), "probe_impulse_ns": mean([r.impulse_ns for r in results]),
               "probe_peak_force_n": max((r.peak_force_n for r in results + parts), default=0.0),
               "validation_probes": len(validation), "calibration_epoch_episodes": epoch,
               "validation_error_after_mm": mean([r.error_after_mm for r in validation])}
    if plan.part_probe:
        details.update(part_probe=True, part_probe_cell_s=part_s, part_probe_failures=sum(not r.ok for r in parts),
                       part_probe_contacts=mean([r.contacts for r in parts]),
                       part_probe_impulse_ns=mean([r.impulse_ns for r in parts]),
                       part_yaw_before_rad=mean([r.yaw_error_before_rad for r in parts]),
                       part_yaw_after_rad=mean([r.yaw_error_after_rad for r in parts]),
                       validation_part_yaw_after_rad=mean([r.yaw_error_after_rad for r in part_validation]))
    return [ctx.record("calibration", "calibration", costs, t0, details=details, extra_cycle_s=probe_s / epoch + part_s,
                       env_steps=sum(r.steps for r in validation + part_validation), sources=[])]


def arm_tuning(ctx: ArmContext) -> list[dict]:
    from hil.budgets.arms.hooks import GainSchedule
    from hil.budgets.arms.tuning import tune, tuned_config
    from hil.cell.protocol import adaptable_cell_of
    from hil.cell.randomization import load_manifest

    t0 = time.monotonic()
    plan = replace(ctx.card.arms.tuning, seed=ctx.card.arms.tuning.seed + ctx.seed)
    manifest = load_manifest(ctx.cfg.cell.manifest or None)
    bins = tuple(b for b in manifest.clearance_bins if b in manifest.slices)
    cfg = replace(ctx.cfg, actor=replace(ctx.cfg.actor, mode="nominal"))
    result = tune(cfg, plan, ctx.card.failure_slice, bins,
                  ctx.progress("tuning: CMA-ES generations", lambda v: f" (best score {v[0]:.3f})"))
    schedules: list = []

    def hooks(env, loop):
        schedules.append(GainSchedule(loop.id, adaptable_cell_of(env), loop.events, result.best, plan.params))
        return [schedules[-1]]

    ctx.evaluate("tuning", tuned_config(cfg, result.best, plan.max_force_swing_n), "", hooks)
    details = {"tuned": result.best, "best_training_score": result.best_score,
               "approved_training_score": result.nominal_score, "candidates": len(result.trials),
               "unstable_candidates": result.unstable, "clipped_candidates": result.clipped,
               "evaluation_gain_fallbacks": schedules[0].fallbacks, "search_s": result.wall_s,
               "nominal_bins": list(bins), "best_by_generation": list(result.best_by_generation)}
    costs = replace(zero_costs(), impulse_ns=result.impulse_ns)
    return [ctx.record("tuning", "tuning", costs, t0, details=details, env_steps=result.env_steps, sources=[])]


def _losses(values: tuple) -> str:
    return " (" + ", ".join(f"{k.removeprefix('loss_')} {v:.3g}" for k, v in values[0].items()) + ")"


def _competence_evals(ctx: ArmContext, name: str, policy: str) -> dict:
    """The demos-only policy and its source on the competence seeds: the failure slice and nominal."""
    from hil.actors.evaluate import evaluate

    n, seed0, out, t0 = ctx.card.arms.dataset.competence_episodes, seed_range("competence").start, {}, time.monotonic()
    for slice_name in dict.fromkeys((ctx.card.failure_slice, "nominal")):
        folder = ctx.out / ARMS_DIR / name / "competence" / slice_name
        src = evaluate(ctx.cfg, ctx.card.baseline, slice_name, n, seed0, folder / "source")
        bc = evaluate(ctx.cfg, policy, slice_name, n, seed0, folder / "demos-only")
        out[slice_name] = {"source": src.rate, "demos_only": bc.rate, "episodes": n,
                           "folder": str(folder.relative_to(ctx.out))}
    ctx.timings["competence evaluations"] = time.monotonic() - t0
    return out


def _act_dataset(ctx: ArmContext, t0: float, uses: list[dict]) -> list[dict]:
    """Under an approved ACT checkpoint: that checkpoint retrained, initialised from it, on its own
    demos plus the person's corrections of it; the competence check's policy is the same
    retraining on the demos alone, which must reproduce the checkpoint."""
    from dataclasses import fields

    from hil.budgets.arms.corrections import CORRECTIONS_DIR
    from hil.chunking import load_chunk_policy
    from hil.learner.act import ACTConfig, train_act

    plan, approved = ctx.card.arms.dataset, ctx.cfg.actor.base_checkpoint
    _, manifest = load_chunk_policy(approved)
    known = {f.name for f in fields(ACTConfig)}
    act_cfg = replace(ACTConfig(**{k: v for k, v in manifest.get("config", {}).items() if k in known}),
                      epochs=plan.epochs, seed=ctx.seed)
    folder = ctx.out / ARMS_DIR / CORRECTIONS_DIR
    corrections = sorted(folder.glob("*.mcap")) if plan.include_corrections else []
    solo = ctx.out / ARMS_DIR / "dataset" / "demos-only" / "policy.safetensors"
    solo_manifest = train_act(ctx.cfg.block.demos, solo, act_cfg, ctx.cfg.cell, init=approved)
    demos_only = {"policy": str(solo.relative_to(ctx.out)), **solo_manifest["metrics"],
                  "evaluations": _competence_evals(ctx, "dataset", str(solo))}
    path = ctx.out / ARMS_DIR / "dataset" / "policy.safetensors"
    m = train_act(ctx.cfg.block.demos, path, act_cfg, ctx.cfg.cell, init=approved, extra=corrections,
                  progress=ctx.progress("dataset: ACT epochs", lambda v: f" (validation L1 {v[0]:.4f})"))
    run_cfg = replace(ctx.cfg, actor=replace(ctx.cfg.actor, mode="nominal", base_checkpoint=str(path)))
    ctx.evaluate("dataset", run_cfg, str(path))
    n_corr = m["metrics"]["correction_samples"]
    details = {"retrained": "the approved ACT checkpoint, initialised from it", "init_sha256": m["init"]["sha256"],
               "demo_samples": m["metrics"]["samples"] - n_corr, "correction_samples": n_corr,
               **{k: v for k, v in m["metrics"].items() if k != "samples"}, "demos_only": demos_only,
               "observation_agreement": observation_agreement(ctx.run_dir, ctx.cfg)}
    return [ctx.record("dataset", "dataset", zero_costs(), t0, policy=str(path), details=details,
                       interventions_used=n_corr, sources=uses)]


def arm_dataset(ctx: ArmContext) -> list[dict]:
    from hil.learner.bc import BCConfig, fit_bc

    t0 = time.monotonic()
    plan = ctx.card.arms.dataset
    data, uses = load_arm_data(ctx, dataset_sources(ctx))
    if ctx.cfg.actor.residual_base == "act":
        return _act_dataset(ctx, t0, uses)
    bc_cfg = BCConfig(hidden=ctx.cfg.learner.hidden, epochs=plan.epochs, seed=ctx.seed)
    demo = data["demo"]
    if demo.sum() >= 10:  # the competence check's policy: BC on the demos alone
        solo, solo_metrics = fit_bc(data["obs"][demo], data["action"][demo], bc_cfg)
        solo_policy = save_arm_policy(ctx, "dataset/demos-only", solo, "bc-residual", solo_metrics)
        demos_only = {"policy": str(Path(solo_policy).relative_to(ctx.out)), **solo_metrics,
                      "evaluations": _competence_evals(ctx, "dataset", solo_policy)}
        agreement = observation_agreement(ctx.run_dir, ctx.cfg)
    else:
        demos_only = {"skipped": f"{int(demo.sum())} demo transitions: nothing to reproduce the source from"}
        agreement = {"agree": False, "rows": 0, "episodes": 0, "mismatched_rows": {}, "skipped": "no demos"}
    net, metrics = fit_bc(data["obs"], data["action"], bc_cfg,
                          ctx.progress("dataset: BC residual epochs", lambda v: f" (validation MSE {v[0]:.4f})"))
    n_corr = int(data["intervened"].sum())
    policy = save_arm_policy(ctx, "dataset", net, "bc-residual", {**metrics, "corrections": n_corr})
    ctx.evaluate("dataset", ctx.cfg, policy)
    details = {"demo_transitions": int(demo.sum()), "correction_transitions": n_corr, **metrics,
               "observation_agreement": agreement, "demos_only": demos_only}
    return [ctx.record("dataset", "dataset", zero_costs(), t0, policy=policy, details=details,
                       interventions_used=n_corr, sources=uses)]


def _offline(ctx: ArmContext, route: str, plan) -> list[dict]:
    from hil.budgets.arms.offline import train_offline
    from hil.learner.bc import BCConfig, bc_split, fit_bc

    data, uses = load_arm_data(ctx, tuple(plan.sources))
    if len(data["obs"]) < plan.min_transitions:
        raise ValueError(f"the sources {', '.join(plan.sources)} hold {len(data['obs'])} transitions, fewer than "
                         f"the card's arms.{route.replace('-', '_')}.min_transitions {plan.min_transitions}")
    # Matched BC: the same rows, the same split. The dataset arm is that very fit when it runs on
    # the same sources with the same settings (fit_bc is deterministic), so its evaluation serves.
    bc_cfg = BCConfig(hidden=ctx.cfg.learner.hidden, epochs=ctx.card.arms.dataset.epochs, seed=ctx.seed)
    train, held = bc_split(len(data["obs"]), bc_cfg)
    t_bc = time.monotonic()
    if "dataset" in ctx.card.arms.run and tuple(plan.sources) == dataset_sources(ctx):
        matched, bc_metrics = "dataset", {"shared_with": "the dataset arm (the same rows, split and settings)"}
        matched_eval = "eval/dataset"
    else:
        from hil.actors.evaluate import evaluate

        bc, bc_metrics = fit_bc(data["obs"], data["action"], bc_cfg, split=(train, held))
        matched = f"{route}-matched-bc"
        bc_policy = save_arm_policy(ctx, matched, bc, "bc-residual", bc_metrics)
        evaluate(ctx.cfg, bc_policy, ctx.card.failure_slice, ctx.card.eval_episodes, seed_range("evaluation").start,
                 ctx.out / ARMS_DIR / matched / "eval")
        matched_eval = f"{ARMS_DIR}/{matched}/eval"
    bc_s = ctx.timings["matched BC"] = time.monotonic() - t_bc
    records = []
    for method in plan.methods:
        t0, name = time.monotonic(), f"{route}-{method}"
        try:
            r = train_offline(method, data, plan.steps, plan.batch_size, ctx.cfg.learner.hidden, ctx.cfg.learner.gamma,
                              seed=ctx.seed, progress=ctx.progress(f"{name}: gradient steps", _losses),
                              train_rows=np.sort(train))
            policy = save_arm_policy(ctx, name, r.net, method, {"steps": r.steps, "transitions": r.transitions,
                                                      "final_losses": r.final_losses})
            ctx.evaluate(name, ctx.cfg, policy)
        except (ValueError, RuntimeError) as exc:
            records.append(failed_record(name, route, exc, t0))
            continue
        details = {"method": method, "steps": r.steps, "transitions": r.transitions, "held_out": len(held),
                   "intervened_transitions": int(data["intervened"].sum()), "demo_transitions": int(data["demo"].sum()),
                   "final_losses": r.final_losses, "fit_s": r.wall_s, "loss_curve": list(r.loss_curve),
                   "matched_bc": {"eval": matched_eval, "fit_s": bc_s, **bc_metrics}}
        records.append(ctx.record(name, route, zero_costs(), t0, policy=policy, details=details, sources=uses))
    return records


def arm_offline(ctx: ArmContext) -> list[dict]:
    return _offline(ctx, "offline", ctx.card.arms.offline)


def arm_offline_replay(ctx: ArmContext) -> list[dict]:
    return _offline(ctx, "offline-replay", ctx.card.arms.offline_replay)


RUNNERS: dict[str, Callable[[ArmContext], list[dict]]] = {
    "residual-zero": arm_residual_zero, "calibration": arm_calibration, "tuning": arm_tuning,
    "dataset": arm_dataset, "offline": arm_offline, "offline-replay": arm_offline_replay}
assert set(RUNNERS) == {n for n in ROUTES if n != "online"}, "every route of the table has a runner"


def failed_record(name: str, route: str, exc: BaseException, t0: float) -> dict:
    return {"name": name, "route": route, "status": "failed", "reason": f"{type(exc).__name__}: {exc}",
            "eval": "", "costs": None, "wall_s": time.monotonic() - t0}


def run_arm(ctx: ArmContext, route: str) -> list[dict]:
    """Run one route; its records are written whether it ran or failed."""
    t0, cpu0 = time.monotonic(), time.process_time()
    ctx.echo(f"arm {route}: running ...")
    try:
        records = RUNNERS[route](ctx)
    except (ValueError, RuntimeError, OSError, CodecError, ConfigError, KeyError, IndexError) as exc:
        records = [failed_record(route, route, exc, t0)]
    # Compute is charged in core-minutes: an arm that ran beside training, niced, took twice
    # the wall-clock for the same work, and its price must not depend on where it was run.
    # A helper's CPU on a spare core is the arm's too.
    share = min(1.0, (time.process_time() - cpu0) / max(1e-9, time.monotonic() - t0))
    for rec in records:
        helpers = [h for h in ctx.helpers if h.name == rec["name"]]
        if rec.get("costs"):
            rec["costs"]["compute_min"] = rec["costs"]["compute_min"] * share + sum(h.cpu_s for h in helpers) / 60.0
            rec["compute_share"] = round(share, 3)  # of one core, over the route's run
        if helpers:
            rec["spare_core"] = [asdict(h) for h in helpers]
    write_records(ctx.out, records, ctx.echo)
    return records


def write_records(out: Path, records: list[dict], echo: Callable[[str], None]) -> None:
    for rec in records:
        folder = out / ARMS_DIR / rec["name"]
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "arm.json").write_text(json.dumps(rec, indent=1, default=float))
        echo(record_line(rec))


def record_line(rec: dict, where: str = "") -> str:
    """The console line of one arm's record: done in N s, or FAILED and why."""
    return f"arm {rec['name']}{where}: " + (f"done in {rec['wall_s']:.0f} s" if rec["status"] == "ok"
                                             else f"FAILED — {rec['reason']}")
