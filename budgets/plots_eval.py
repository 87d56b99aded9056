"""The report's plots of what was evaluated and learned (matplotlib figures; `hil.budgets.plots`
saves them):

    checkpoints   each checkpoint's validation success against env steps and against the
                  learner's wall-clock, the candidate's evaluation with its 95 % interval, the
                  baseline's interval as a band and the card's KPI as a line
    learner       critic loss, actor loss, temperature α and Q(s, π(s)) against updates
    force_hist    wrist-force distributions per control step, baseline against candidate
    stage_b       Stage B: success per slice and stress factor, baseline beside candidate
    attribution   every arm's success (95 %) against its cost, free arms at zero on a
                  symmetric-log axis, and the ΔV each is credited with (the verdict's measure)
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = ["checkpoints_figure", "learner_figure", "force_hist_figure", "stage_b_figure", "attribution_figure",
           "learner_rows", "yerr"]

_BASE, _CAND = "tab:blue", "tab:red"


def learner_rows(run_dir: Path) -> list[dict]:
    """learner/metrics.jsonl (one row per checkpoint), each with `wall_s`: seconds since the
    learner first started (a resumed learner's rows go on from its predecessor's)."""
    path = Path(run_dir) / "learner" / "metrics.jsonl"
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.is_file() else []
    if rows:
        origin = rows[0]["stamp"] - rows[0].get("since_start_s", 0.0)
        for r in rows:
            r["wall_s"] = r["stamp"] - origin
    return rows


def _version(path: str) -> int | None:
    stem = Path(path).stem  # policy-000012
    return int(stem.rsplit("-", 1)[1]) if "-" in stem and stem.rsplit("-", 1)[1].isdigit() else None


def yerr(a: dict) -> list[list[float]]:
    """matplotlib's asymmetric error bar of a rate and its 95 % interval (never negative: a rate
    rounded at an interval's end)."""
    return [[max(0.0, a["rate"] - a["ci95"][0])], [max(0.0, a["ci95"][1] - a["rate"])]]


def _interval(ax, a: dict, x: float, color: str, label: str, marker: str = "o") -> None:
    ax.errorbar([x], [a["rate"]], yerr=yerr(a), fmt=marker, color=color, capsize=4, ms=8, label=label)


def checkpoints_figure(plt, report: dict, card, metrics: list[dict]):
    """Two panels sharing the success axis: against env steps, and against wall-clock minutes."""
    arms = report["success"][card.failure_slice]
    base, cand = arms.get("baseline"), arms.get("candidate")
    by_version = {r["version"]: r for r in metrics}
    sel = [(by_version.get(_version(r["checkpoint"])), r["validation_success"]) for r in
           report.get("checkpoint_selection", [])]
    sel = [(m, v) for m, v in sel if m is not None]
    chosen = by_version.get(_version(report.get("candidate_checkpoint", "") or ""))
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), sharey=True)
    for ax, key, scale, xlabel in ((axes[0], "received", 1.0, "env steps"),
                                   (axes[1], "wall_s", 1 / 60, "learner wall-clock (min)")):
        if base:
            ax.axhspan(base["ci95"][0], base["ci95"][1], color=_BASE, alpha=0.15,
                       label=f"baseline 95 % ({base['rate']:.2f}, n={base['episodes']})")
            ax.axhline(base["rate"], color=_BASE, lw=1)
        ax.axhline(card.thresholds.kpi_success, color="k", ls="--", lw=1, label=f"KPI {card.thresholds.kpi_success:.2f}")
        if sel:
            xs = [m[key] * scale for m, _ in sel]
            ax.plot(xs, [v for _, v in sel], "o-", color="0.45", ms=5, label="checkpoints (validation seeds)")
        if cand and chosen is not None:
            _interval(ax, cand, chosen[key] * scale, _CAND, f"candidate (evaluation, n={cand['episodes']})", "D")
        ax.set(xlabel=xlabel, ylim=(-0.02, 1.02))
    axes[0].set_ylabel("evaluator success")
    axes[0].set_title(f"checkpoints on {card.failure_slice}", fontsize=10)
    axes[1].set_title("the same, against time", fontsize=10)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=7, loc="upper center", bbox_to_anchor=(0.5, 0.02), ncol=4, frameon=False)
    if not sel:
        axes[0].text(0.5, 0.5, "no checkpoint was evaluated", transform=axes[0].transAxes, ha="center", color="0.4")
    return fig


def learner_figure(plt, metrics: list[dict]):
    fig, axes = plt.subplots(2, 2, figsize=(8, 4.6), sharex=True)
    x = np.array([r["updates"] for r in metrics], float)
    for ax, key, title, log in ((axes[0, 0], "critic_loss", "critic loss", True),
                                (axes[0, 1], "actor_loss", "actor loss", False),
                                (axes[1, 0], "alpha", "temperature α", True),
                                (axes[1, 1], "q_policy", "Q(s, π(s)), batch mean", False)):
        ys = [(u, r[key]) for u, r in zip(x, metrics) if key in r and np.isfinite(r[key])]
        if ys and (not log or all(v > 0 for _, v in ys)):
            ax.plot([u for u, _ in ys], [v for _, v in ys], ".-", color="tab:purple", ms=4)
            if log:
                ax.set_yscale("log")
        else:
            ax.text(0.5, 0.5, "not recorded", transform=ax.transAxes, ha="center", color="0.4")
        ax.set_title(title, fontsize=9)
    for ax in axes[1]:
        ax.set_xlabel("critic updates")
    fig.suptitle("learner, one point per checkpoint (the last update's batch)", fontsize=10)
    return fig


def _forces(folder: Path) -> np.ndarray:
    from hil.records import read_episode

    return np.array([s["force_n"] for f in sorted(Path(folder).rglob("*.mcap")) for s in read_episode(f)[0]], float)


def force_hist_figure(plt, run_dir: Path, card):
    """Wrist force per control step on the evaluation seeds; None without both evaluations."""
    base, cand = _forces(Path(run_dir) / "eval" / "baseline"), _forces(Path(run_dir) / "eval" / "candidate")
    if not (len(base) and len(cand)):
        return None
    fig, ax = plt.subplots(figsize=(6, 3.4))
    top = max(float(np.percentile(np.concatenate([base, cand]), 99.5)), card.thresholds.peak_force_n * 1.1, 1.0)
    bins = np.linspace(0.0, top, 40)
    for forces, color, name in ((base, _BASE, "baseline"), (cand, _CAND, "candidate")):
        ax.hist(np.clip(forces, 0, top), bins=bins, histtype="step", lw=1.6, color=color, density=True,
                label=f"{name}: median {np.median(forces):.1f} N, p99 {np.percentile(forces, 99):.1f} N")
    ax.axvline(card.thresholds.peak_force_n, color="k", ls="--", lw=1,
               label=f"peak-force event > {card.thresholds.peak_force_n:.0f} N")
    ax.set(xlabel="wrist force per step (N)", ylabel="density (log)", yscale="log",
           title=f"wrist force on the evaluation seeds ({card.failure_slice})")
    ax.legend(fontsize=7)
    return fig


def stage_b_figure(plt, report: dict):
    """Stage B's slices as paired bars with 95 % intervals; None when Stage B did not run."""
    rows = report.get("stages", {}).get("B", {}).get("slices", {})
    if not rows:
        return None
    names = list(rows)
    fig, ax = plt.subplots(figsize=(max(6, 0.8 * len(names) + 2), 3.6))
    x = np.arange(len(names))
    for k, (arm, color) in enumerate((("baseline", _BASE), ("candidate", _CAND))):
        rates = np.array([rows[n][arm]["rate"] for n in names])
        lo = np.maximum(0.0, rates - np.array([rows[n][arm]["ci95"][0] for n in names]))
        hi = np.maximum(0.0, np.array([rows[n][arm]["ci95"][1] for n in names]) - rates)
        ax.bar(x + (k - 0.5) * 0.38, rates, 0.38, yerr=[lo, hi], capsize=2, color=color,
               label=f"{arm} (n={rows[names[0]][arm]['episodes']} per slice)")
    labels = [rows[n]["factor"] and f"stress:\n{rows[n]['factor']}" or n for n in names]
    ax.set_xticks(x, labels, fontsize=7, rotation=30, ha="right")
    ax.set(ylabel="evaluator success", ylim=(0, 1.05), title="Stage B: every slice and stress factor")
    ax.legend(fontsize=7)
    return fig


def attribution_figure(plt, report: dict, card):
    """Left: success against cost (symlog: a free arm sits at 0); right: the ΔV each arm is
    credited with, the verdict's measure, with the card's minimum. One colour per arm."""
    rows = [r for r in (report.get("attribution") or {}).get("rows", []) if r["status"] == "ok"]
    if not rows:
        return None
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 5.0), gridspec_kw={"width_ratios": [1.25, 1]})
    colors = plt.get_cmap("tab10")
    order = sorted(rows, key=lambda r: r.get("delta_v", 0.0))
    base = report["success"][card.failure_slice].get("baseline")
    for i, r in enumerate(order):
        c = colors(i % 10)
        best = bool(r.get("best"))
        ax.errorbar([r["cost"]], [r["rate"]], yerr=yerr(r),
                    fmt="*" if best else "o", ms=14 if best else 7, capsize=3, color=c,
                    markeredgecolor="k" if best else c, label=r["arm"] + (" ★ (the verdict's row)" if best else ""))
        bx.barh(i, r.get("delta_v", 0.0), color=c, edgecolor="k" if best else c, lw=1.5 if best else 0.5)
    if base:
        ax.axhspan(base["ci95"][0], base["ci95"][1], color=_BASE, alpha=0.12, label="baseline 95 %")
    ax.axhline(card.thresholds.kpi_success, color="k", lw=0.8, ls="--", label="KPI")
    top = max(r["cost"] for r in rows)
    ax.set_xscale("symlog", linthresh=max(1.0, top / 1000))
    ax.set(xlabel=f"cost ({card.delta_v.unit}; symmetric log, 0 = free)", ylabel="evaluator success",
           ylim=(-0.06, 1.06), xlim=(-0.1, top * 2 + 1), title="success against cost")
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=3, frameon=False)
    bx.set_yticks(range(len(order)), [r["arm"] for r in order], fontsize=8)
    bx.axvline(card.delta_v.min_delta_v, color="k", ls="--", lw=0.8, label=f"minimum ΔV {card.delta_v.min_delta_v:g}")
    bx.axvline(0, color="0.5", lw=0.6)
    bx.set(xlabel=f"ΔV ({card.delta_v.unit})", title="ΔV credited (what the verdict compares)")
    bx.legend(fontsize=7, loc="lower right")
    return fig
