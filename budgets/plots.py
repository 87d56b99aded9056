"""The report's PNG plots, from the run's records (matplotlib, Agg backend).

    success.png        evaluator success against env steps: training episodes (rolling; "under
                       supervision" only when a supervisor watched), the baseline's 95 % band,
                       the card's KPI, and the candidate's evaluation with its interval
    checkpoints.png    each evaluated checkpoint against env steps and wall-clock (plots_eval)
    learner.png        critic and actor loss, α and Q(s, π(s)) against updates (plots_eval)
    interventions.png  intervention rate against env steps, and by fifth of the block as bars
    force_events.png   peak-force events per episode against env steps
    force_hist.png     wrist force per step, baseline against candidate (plots_eval)
    stage_b.png        Stage B's slices and stress factors, baseline beside candidate (plots_eval)
    budget.png         burn-down: fraction of each meter's limit used against env steps
    attribution.png    every arm's success against its cost, and its ΔV (plots_eval)
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from hil import ENV_ID  # noqa: E402
from hil.budgets.card import ExperimentCard  # noqa: E402
from hil.budgets.plots_eval import (attribution_figure, checkpoints_figure, force_hist_figure,  # noqa: E402
                                    learner_figure, learner_rows, stage_b_figure, yerr)
from hil.budgets.timeline import training_timeline  # noqa: E402

__all__ = ["write_plots"]


def _rolling(x: np.ndarray, w: int) -> np.ndarray:
    if len(x) == 0:
        return x
    w = max(1, min(w, len(x)))
    return np.convolve(x, np.ones(w) / w, mode="valid")


def _window(n: int, w: int) -> int:
    """The rolling window: `w` episodes, or a third of a short block's (a curve, not one point)."""
    return max(1, min(w, n // 3 if n < 3 * w else w))


def _success_figure(card: ExperimentCard, report: dict, rows: list[dict], x: np.ndarray, w: int):
    """Training episodes' rolling success beside the baseline's band, the KPI and the candidate."""
    arms = report["success"][card.failure_slice]
    iv = report.get("interventions", {})
    supervised = bool(iv.get("supervisor") or iv.get("takeovers") or "supervision" in report.get("human_minutes_by_role", {}))
    fig, ax = plt.subplots(figsize=(6.5, 3.6))
    base = arms.get("baseline")
    if base:
        ax.axhspan(base["ci95"][0], base["ci95"][1], color="tab:blue", alpha=0.15,
                   label=f"baseline 95 % ({base['rate']:.2f}, n={base['episodes']})")
    ax.axhline(card.thresholds.kpi_success, color="k", ls="--", lw=1, label=f"KPI {card.thresholds.kpi_success:.2f}")
    if len(rows):
        win = _window(len(rows), w)
        ax.plot(x[win - 1:], _rolling(np.array([r["success"] for r in rows], float), win), color="0.45",
                label=f"training episodes ({'under supervision, ' if supervised else ''}rolling {win})")
    end = x[-1] if len(x) else 0
    cand = arms.get("candidate")
    if cand:
        ax.errorbar([end], [cand["rate"]], yerr=yerr(cand),
                    fmt="D", color="tab:red", capsize=4, label=f"candidate (evaluation, n={cand['episodes']})")
    ax.set(xlabel="env steps", ylabel="evaluator success", ylim=(-0.02, 1.02),
           title=f"success on {card.failure_slice}: training against the evaluations")
    ax.legend(fontsize=7)
    return fig


def _interventions_figure(report: dict, rows: list[dict], x: np.ndarray, w: int):
    """The rolling intervention rate, and the rate by fifth of the block as bars."""
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(9, 3.2), gridspec_kw={"width_ratios": [1.6, 1]})
    if len(rows):
        y = np.array([r["operator_steps"] / max(1, r["steps"]) for r in rows], float)
        win = _window(len(rows), w)
        ax.plot(x[win - 1:], _rolling(y, win))
    ax.set(xlabel="env steps", ylabel="operator steps / steps", title="intervention rate (rolling)")
    fifths = report.get("interventions", {}).get("by_steps", [])
    if fifths:
        bx.bar(range(1, len(fifths) + 1), [f["rate"] for f in fifths], color="tab:orange")
        trend = report["interventions"].get("trend") or {}
        bx.set_title("by fifth of the block" + (f": {trend['direction']}, slope {trend['slope']:+.3f}"
                                                 if trend.get("slope") is not None else ""), fontsize=9)
    else:
        bx.text(0.5, 0.5, "no supervisor", transform=bx.transAxes, ha="center", color="0.4")
    bx.set(xlabel="fifth", ylabel="intervention rate")
    return fig


def _force_events_figure(card: ExperimentCard, rows: list[dict], x: np.ndarray, w: int):
    fig, ax = plt.subplots(figsize=(6, 3))
    if len(rows):
        win = _window(len(rows), w)
        ax.plot(x[win - 1:], _rolling(np.array([r["peaks"] for r in rows], float), win), color="tab:red")
    ax.set(xlabel="env steps", ylabel="events / episode (rolling)",
           title=f"peak-force events (> {card.thresholds.peak_force_n:.0f} N) in training")
    return fig


def _budget_figure(card: ExperimentCard, rows: list[dict], x: np.ndarray):
    """Burn-down: each meter's cumulative use as a fraction of the card's limit."""
    fig, ax = plt.subplots(figsize=(6, 3.5))
    b = card.budget
    cum = {"env_steps": x, "episodes": np.arange(1, len(rows) + 1, dtype=float),
           "takeovers": np.cumsum([r["takeovers"] for r in rows]),
           "human_minutes": np.cumsum([r["human_s"] for r in rows]) / 60.0,
           "reset_minutes": np.cumsum([r["reset_s"] for r in rows]) / 60.0,
           "contact_cycles": np.cumsum([r["contacts"] for r in rows]),
           "force_impulse_ns": np.cumsum([r["impulse"] for r in rows]),
           "peak_force_events": np.cumsum([r["peaks"] for r in rows]),
           "protective_stops": np.cumsum([r["pstops"] for r in rows])}
    for meter, used in cum.items():
        if len(rows):
            ax.plot(x, np.asarray(used, float) / getattr(b, meter), label=meter)
    ax.axhline(1.0, color="k", lw=0.8, ls="--")
    ax.set(xlabel="env steps", ylabel="fraction of limit used", title="budget burn-down")
    if len(rows):
        ax.legend(fontsize=6, ncol=2)
    return fig


def write_plots(run_dir: Path, card: ExperimentCard, report: dict, period_s: float = 0.1) -> list[Path]:
    """Write every plot the records allow under `run_dir/report`; returns the PNGs' paths."""
    out = Path(run_dir) / "report"
    out.mkdir(parents=True, exist_ok=True)
    rows = training_timeline(run_dir, card.thresholds.peak_force_n, period_s,
                             "supervision" in report.get("human_minutes_by_role", {}))
    x = np.array([r["cum_steps"] for r in rows], float)
    w = 20  # episodes in a rolling window
    metrics = learner_rows(run_dir)
    stock_env = card.env_id != ENV_ID  # no wrist: its force is zero throughout
    figures = [("success.png", _success_figure(card, report, rows, x, w)),
               ("checkpoints.png", checkpoints_figure(plt, report, card, metrics)),
               ("learner.png", learner_figure(plt, metrics) if metrics else None),
               ("interventions.png", _interventions_figure(report, rows, x, w)),
               ("force_events.png", _force_events_figure(card, rows, x, w)),
               ("force_hist.png", None if stock_env else force_hist_figure(plt, run_dir, card)),
               ("stage_b.png", stage_b_figure(plt, report)),
               ("budget.png", _budget_figure(card, rows, x)),
               ("attribution.png", attribution_figure(plt, report, card))]
    paths = []
    for name, fig in figures:
        if fig is None:
            continue
        fig.tight_layout()
        fig.savefig(out / name, dpi=90, bbox_inches="tight")  # a legend below the axes stays in
        plt.close(fig)
        paths.append(out / name)
    return paths
