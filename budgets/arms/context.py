"""What every arm runner of `hil.budgets.arms.runners` is given (`ArmContext`: the block's folder
and config, the card, the evaluation that every arm shares, its record) and the helpers they
share: where arm records go, a policy saved as an arm's, the data sources loaded (the baseline's
corrections collected first when a source needs them).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

from hil.budgets.arms.routes import ROUTES
from hil.budgets.arms.sources import load_sources
from hil.budgets.arms.spare import SpareCores, evaluate_sharing
from hil.budgets.arms.watched import SUPERVISED_DIR, watched_evaluation
from hil.budgets.ledger import Costs
from hil.config import HilConfig, to_dict
from hil.seeds import seed_range

__all__ = ["ARMS_DIR", "ArmContext", "zero_costs", "save_arm_policy", "dataset_sources", "load_arm_data"]

ARMS_DIR = "arms"


def _quiet(label: str, extra=None):
    return lambda *a: None


@dataclass(frozen=True)
class ArmContext:
    run_dir: Path  # the block's folder: config, card, demos, replay
    out: Path  # where the arm's records go (the block's folder, or another for an ad-hoc run)
    cfg: HilConfig
    card: object  # ExperimentCard
    echo: Callable[[str], None] = print
    seed: int = 0  # the route's own randomness (CMA-ES, network init)
    progress: Callable = _quiet  # progress(label, extra) -> callback(i, n, *values)
    timings: dict = field(default_factory=dict)  # s spent on what the verdict's rules added (watching, competence)
    spare: SpareCores = field(default_factory=SpareCores)  # cores the block has left idle (none by default)
    helpers: list = field(default_factory=list)  # HelperUse of every evaluation that used a spare core

    @property
    def period(self) -> float:
        return 1.0 / self.cfg.cell.control_hz

    def evaluate(self, name: str, run_cfg: HilConfig, policy: str = "", hooks=None):
        """Unassisted on the evaluation seeds (the primary figure), then watched by the person;
        without hooks, a share of both on a spare core once the block leaves one idle."""
        from hil.actors.evaluate import evaluate

        n, w = self.card.eval_episodes, self.card.arms.supervised_episodes
        slice_name, seed0 = self.card.failure_slice, seed_range("evaluation").start
        progress = self.progress(f"{name}: evaluating", lambda v: f" (successes {v[0]})")
        watched = (watched_evaluation, (self.cfg, run_cfg, policy, slice_name, w, self.out / SUPERVISED_DIR / name,
                                        hooks, self.cfg.block.seed), {}) if w > 0 else None
        if hooks is not None:  # hooks hold this process's state (the tuning arm counts its fallbacks)
            row = evaluate(self.cfg, policy, slice_name, n, seed0, self.out / "eval" / name, progress, hooks, run_cfg)
            if watched is not None:
                t0 = time.monotonic()
                watched[0](*watched[1])
                self.timings[f"watched {name}"] = time.monotonic() - t0
            return row
        shared = evaluate_sharing(self.spare, name, self.cfg, policy, slice_name, n, seed0, self.out / "eval" / name,
                                  progress, run_cfg, watched, w, self.echo)
        if watched is not None:
            self.timings[f"watched {name}"] = shared.watched_s
        if shared.helper is not None:
            self.helpers.append(shared.helper)
        return shared.row

    def record(self, name: str, route: str, costs: Costs, started: float, **fields) -> dict:
        return {"name": name, "route": route, "status": "ok", "reason": "", "eval": f"eval/{name}",
                "rl_dependent": ROUTES[route].rl_dependent, "cheaper": ROUTES[route].cheaper,
                "costs": asdict(replace(costs, compute_min=(time.monotonic() - started) / 60.0)),
                "wall_s": time.monotonic() - started, "timings": dict(self.timings), **fields}


def zero_costs() -> Costs:
    return Costs(0.0, 0.0, 0.0, 0.0, 0.0, 0)


def save_arm_policy(ctx: ArmContext, name: str, net, kind: str, metrics: dict) -> str:
    from hil.policy import save_policy

    path = ctx.out / ARMS_DIR / name / "policy.safetensors"
    save_policy(path, net, 0, {"kind": kind, "actor": to_dict(ctx.cfg.actor), "metrics": metrics})
    return str(path)


def dataset_sources(ctx: ArmContext) -> tuple[str, ...]:
    return ("demos", "baseline-corrections") if ctx.card.arms.dataset.include_corrections else ("demos",)


def load_arm_data(ctx: ArmContext, sources: tuple[str, ...]) -> tuple[dict, list[dict]]:
    """The sources' rows; the baseline's corrections are collected first when they are among them
    (once per block: the other arms reuse the folder)."""
    folder = None
    if "baseline-corrections" in sources:
        from hil.budgets.arms.corrections import CORRECTIONS_DIR, collect_corrections

        folder = ctx.out / ARMS_DIR / CORRECTIONS_DIR
        t0 = time.monotonic()
        collect_corrections(ctx.cfg, ctx.card.failure_slice, ctx.card.arms.corrections.watched_episodes, folder,
                            ctx.cfg.block.seed)
        ctx.timings["corrections (collected or reused)"] = time.monotonic() - t0
    return load_sources(ctx.run_dir, ctx.cfg, sources, ctx.card.arms.prior.path, folder)
