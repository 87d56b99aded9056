"""The report's PNG plots, from the run's MCAP files (matplotlib, Agg backend).

    success.png       evaluator success against env steps: training episodes (supervised,
                      rolling), the final candidate and the baseline with 95 % intervals
    interventions.png intervention rate (operator steps / steps) against env steps
    force_events.png  peak-force events per episode against env steps
    budget.png        burn-down: fraction of each meter's limit used against env steps
    attribution.png   every arm's success (95 %) against its cost in ΔV units (★: the row the verdict rests on)
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from hil.budgets.card import ExperimentCard  # noqa: E402
from hil.budgets.timeline import training_timeline  # noqa: E402

__all__ = ["write_plots"]


def _rolling(x: np.ndarray, w: int) -> np.ndarray:
    if len(x) == 0:
        return x
    w = max(1, min(w, len(x)))
    return np.convolve(x, np.ones(w) / w, mode="valid")


def write_plots(run_dir: Path, card: ExperimentCard, report: dict, period_s: float = 0.1) -> list[Path]:
    out = Path(run_dir) / "report"
    out.mkdir(parents=True, exist_ok=True)
    rows = training_timeline(run_dir, card.thresholds.peak_force_n, period_s,
                             "supervision" in report.get("human_minutes_by_role", {}))
    x = np.array([r["cum_steps"] for r in rows], float)
    w = 20
    paths = []

    def save(fig, name):
        fig.tight_layout()
        fig.savefig(out / name, dpi=90)
        plt.close(fig)
        paths.append(out / name)

    arms = report["success"][card.failure_slice]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    if len(rows):
        ax.plot(x[w - 1:] if len(x) >= w else x[-1:], _rolling(np.array([r["success"] for r in rows], float), w),
                label=f"training episodes (supervised, rolling {w})", color="0.6")
    end = x[-1] if len(x) else 0
    for name, color in (("baseline", "tab:blue"), ("candidate", "tab:red")):
        a = arms.get(name)
        if a:
            ax.errorbar([end if name == "candidate" else 0], [a["rate"]],
                        yerr=[[a["rate"] - a["ci95"][0]], [a["ci95"][1] - a["rate"]]], fmt="o", color=color,
                        capsize=4, label=f"{name} (evaluator, n={a['episodes']})")
    ax.set(xlabel="env steps", ylabel="evaluator success", ylim=(-0.02, 1.02), title=card.failure_slice)
    ax.legend(fontsize=7)
    save(fig, "success.png")

    for name, key, ylabel in (("interventions.png", "operator_steps", "intervention rate"),
                              ("force_events.png", "peaks", f"peak-force events (> {card.thresholds.peak_force_n:.0f} N) / ep")):
        fig, ax = plt.subplots(figsize=(6, 3))
        if len(rows):
            y = np.array([r[key] / max(1, r["steps"]) if key == "operator_steps" else r[key] for r in rows], float)
            ax.plot(x[w - 1:] if len(x) >= w else x[-1:], _rolling(y, w))
        ax.set(xlabel="env steps", ylabel=ylabel)
        save(fig, name)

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
    save(fig, "budget.png")

    table = report.get("attribution")
    ok = [r for r in (table or {}).get("rows", []) if r["status"] == "ok"]
    if ok:
        fig, ax = plt.subplots(figsize=(6, 3.8))
        for r in ok:
            cost = max(r["cost"], 0.1)  # log axis: a free route sits at 0.1
            ax.errorbar([cost], [r["rate"]], yerr=[[r["rate"] - r["ci95"][0]], [r["ci95"][1] - r["rate"]]],
                        fmt="*" if r.get("best") else "o", ms=12 if r.get("best") else 6, capsize=3,
                        color="tab:red" if r["route"] == "online" else None)
            ax.annotate(r["arm"], (cost, r["rate"]), textcoords="offset points", xytext=(5, 4), fontsize=7)
        base = arms.get("baseline")
        if base:
            ax.axhline(base["rate"], color="tab:blue", lw=0.8, ls=":", label="baseline")
        ax.axhline(card.thresholds.kpi_success, color="k", lw=0.8, ls="--", label="KPI")
        ax.set(xscale="log", xlabel=f"cost ({card.delta_v.unit}; log)", ylabel="evaluator success",
               ylim=(-0.02, 1.02), title="attribution: success against cost")
        ax.legend(fontsize=7)
        save(fig, "attribution.png")
    return paths
