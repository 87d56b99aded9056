"""The report's PNG plots, from the run's MCAP files (matplotlib, Agg backend).

    success.png       evaluator success against env steps: training episodes (supervised,
                      rolling), the final candidate and the baseline with 95 % intervals
    interventions.png intervention rate (operator steps / steps) against env steps
    force_events.png  peak-force events per episode against env steps
    budget.png        burn-down: fraction of each meter's limit used against env steps
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from hil.budgets.card import ExperimentCard  # noqa: E402
from hil.records import CHARGE_TOPIC, EPISODE_TOPIC, RESET_TOPIC, STEP_TOPIC, read_topics  # noqa: E402

__all__ = ["training_timeline", "write_plots"]


def training_timeline(run_dir: Path, card: ExperimentCard, period_s: float, supervised: bool = False) -> list[dict]:
    """One row per training episode, actors interleaved round-robin, with cumulative steps."""
    per_actor = []
    for actor_dir in sorted(Path(run_dir).glob("actors/*/episodes")):
        rows = []
        for f in sorted(actor_dir.glob("*.mcap")):
            t = read_topics(f)
            st = t.get(STEP_TOPIC, [])
            ep = (t.get(EPISODE_TOPIC) or [{}])[-1]
            forces = [s["force_n"] for s in st]
            rows.append({"steps": len(st), "success": bool(ep.get("success", False)),
                         "operator_steps": sum(s["intervened"] for s in st),
                         "takeovers": ep.get("takeovers", 0),
                         "peaks": sum(x > card.thresholds.peak_force_n for x in forces),
                         "impulse": sum(forces) * period_s,
                         "contacts": sum(1 for a, b in zip([0.0] + forces, forces) if b > 2.0 >= a),
                         "reset_s": sum(r["duration_s"] for r in t.get(RESET_TOPIC, [])),
                         "human_s": sum(c["seconds"] for c in t.get(CHARGE_TOPIC, []))
                         + (len(st) * period_s if supervised else 0.0),
                         "pstops": sum(r["state"] == "protective_stop" for r in t.get(RESET_TOPIC, []))})
        per_actor.append(rows)
    merged, total = [], 0
    for i in range(max((len(r) for r in per_actor), default=0)):
        for rows in per_actor:
            if i < len(rows):
                total += rows[i]["steps"]
                merged.append({**rows[i], "cum_steps": total})
    return merged


def _rolling(x: np.ndarray, w: int) -> np.ndarray:
    if len(x) == 0:
        return x
    w = max(1, min(w, len(x)))
    return np.convolve(x, np.ones(w) / w, mode="valid")


def write_plots(run_dir: Path, card: ExperimentCard, report: dict, period_s: float = 0.1) -> list[Path]:
    out = Path(run_dir) / "report"
    out.mkdir(parents=True, exist_ok=True)
    rows = training_timeline(run_dir, card, period_s, "supervision" in report.get("human_minutes_by_role", {}))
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
    return paths
