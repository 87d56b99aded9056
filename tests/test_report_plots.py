"""The report's pictures, checked for what they show (colours where the data puts them), from a
real block's records and from small hand-made reports whose every number is known."""

import json
from pathlib import Path

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from hil.budgets.card import DEFAULT_CARD, load_card  # noqa: E402

TAB = {"blue": (31, 119, 180), "red": (214, 39, 40), "orange": (255, 127, 14), "purple": (148, 103, 189),
       "green": (44, 160, 44)}


def _pixels(fig) -> np.ndarray:
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[:, :, :3].copy()
    plt.close(fig)
    return img


def _count(img: np.ndarray, color, tol: int = 10) -> int:
    return int((np.abs(img.astype(int) - np.array(color)).max(-1) <= tol).sum())


def _png(path: Path) -> np.ndarray:
    return plt.imread(str(path))[:, :, :3].__mul__(255).round().astype(np.uint8)


def _report(card, rows=None, checkpoints=()):
    base = {"rate": 0.5, "ci95": [0.4, 0.6], "episodes": 100}
    cand = {"rate": 0.8, "ci95": [0.72, 0.86], "episodes": 100}
    return {"success": {card.failure_slice: {"baseline": base, "candidate": cand}},
            "checkpoint_selection": [{"checkpoint": f"x/policy-{v:06d}.safetensors", "validation_success": s}
                                     for v, s in checkpoints],
            "candidate_checkpoint": "x/policy-000003.safetensors", "attribution": {"rows": rows or []}}


def test_checkpoints_are_placed_by_env_steps_and_time_against_the_kpi_and_the_baseline_band():
    from hil.budgets.plots_eval import checkpoints_figure

    card = load_card(DEFAULT_CARD)
    metrics = [{"version": v, "received": 1000 * v, "wall_s": 60.0 * v} for v in (1, 2, 3)]
    fig = checkpoints_figure(plt, _report(card, checkpoints=[(1, 0.2), (2, 0.5), (3, 0.9)]), card, metrics)
    left, right = fig.axes[:2]
    assert [t.get_text() for t in (left.xaxis.label, right.xaxis.label)] == ["env steps", "learner wall-clock (min)"]
    (line,) = [ln for ln in left.lines if ln.get_marker() == "o"]
    assert list(line.get_xdata()) == [1000, 2000, 3000] and list(line.get_ydata()) == [0.2, 0.5, 0.9]
    (tline,) = [ln for ln in right.lines if ln.get_marker() == "o"]
    assert list(tline.get_xdata()) == [1.0, 2.0, 3.0]  # minutes
    kpi = [ln for ln in left.lines if ln.get_linestyle() == "--"]
    assert kpi and kpi[0].get_ydata()[0] == card.thresholds.kpi_success
    img = _pixels(fig)
    assert _count(img, TAB["red"], 30) > 50  # the candidate's diamond and interval
    assert _count(img, (210, 227, 240), 15) > 5000  # the baseline's band (tab:blue at 15 %)


def test_attribution_puts_a_free_arm_at_zero_and_plots_the_delta_v_the_verdict_uses():
    from hil.budgets.plots_eval import attribution_figure

    card = load_card(DEFAULT_CARD)
    rows = [{"arm": "residual-zero", "route": "residual-zero", "status": "ok", "rate": 0.5, "ci95": [0.4, 0.6],
             "cost": 0.0, "delta_v": 0.0},
            {"arm": "calibration", "route": "calibration", "status": "ok", "rate": 0.95, "ci95": [0.9, 0.98],
             "cost": 30.0, "delta_v": 6000.0, "best": True},
            {"arm": "online-rl", "route": "online", "status": "ok", "rate": 0.8, "ci95": [0.7, 0.87],
             "cost": 600.0, "delta_v": -700.0},
            {"arm": "tuning", "route": "tuning", "status": "not run"}]
    fig = attribution_figure(plt, _report(card, rows), card)
    ax, bx = fig.axes[:2]
    assert ax.get_xscale() == "symlog"
    xs = sorted(float(line.get_xdata()[0]) for line in ax.lines if len(line.get_xdata()) == 1 and line.get_marker()
                in ("o", "*"))
    assert xs == [0.0, 30.0, 600.0]  # the free arm at 0, not at a made-up 0.1
    widths = sorted(p.get_width() for p in bx.patches)
    assert widths == [-700.0, 0.0, 6000.0]  # ΔV, one bar per arm that ran
    assert [t.get_text() for t in bx.get_yticklabels()] == ["online-rl", "residual-zero", "calibration"]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "calibration ★ (the verdict's row)" in labels and "tuning" not in labels
    colors = {line.get_color() for line in ax.lines if line.get_marker() in ("o", "*")}
    assert len(colors) == 3  # one colour per arm, none shared


def test_force_histograms_and_stage_b_bars_and_learner_curves_from_known_numbers(tmp_path):
    from hil.budgets.plots_eval import learner_figure, stage_b_figure

    slices = {n: {"baseline": {"rate": b, "ci95": [b - 0.1, min(1, b + 0.1)], "episodes": 20},
                  "candidate": {"rate": c, "ci95": [c - 0.1, min(1, c + 0.1)], "episodes": 20}, "factor": f}
              for n, b, c, f in (("nominal", 0.9, 0.95, ""), ("tight-offset-stress-friction", 0.4, 0.7, "friction"))}
    fig = stage_b_figure(plt, {"stages": {"B": {"slices": slices}}})
    heights = sorted(round(p.get_height(), 3) for p in fig.axes[0].patches)
    assert heights == [0.4, 0.7, 0.9, 0.95]
    assert [t.get_text() for t in fig.axes[0].get_xticklabels()] == ["nominal", "stress:\nfriction"]
    plt.close(fig)
    assert stage_b_figure(plt, {"stages": {"B": {"slices": {}}}}) is None
    metrics = [{"updates": 100 * i, "critic_loss": 1.0 / i, "actor_loss": -0.1 * i, "alpha": 0.01, "q_policy": 0.2 * i}
               for i in range(1, 6)]
    fig = learner_figure(plt, metrics)
    titles = [a.get_title() for a in fig.axes]
    assert titles == ["critic loss", "actor loss", "temperature α", "Q(s, π(s)), batch mean"]
    assert list(fig.axes[3].lines[0].get_ydata()) == pytest.approx([0.2, 0.4, 0.6, 0.8, 1.0])
    assert fig.axes[0].get_yscale() == "log"
    plt.close(fig)


@pytest.mark.slow
@pytest.mark.xdist_group("shared_block")
def test_a_blocks_report_has_every_picture_with_its_content(shared_block):
    out, _, _ = shared_block
    report = out / "report"
    for name in ("success", "checkpoints", "learner", "interventions", "force_events", "force_hist", "stage_b",
                 "budget", "attribution"):
        assert (report / f"{name}.png").is_file(), name
        assert f"({name}.png)" in (report / "report.md").read_text()
    success = _png(report / "success.png")
    assert _count(success, TAB["red"], 30) > 30 and _count(success, (210, 227, 240), 20) > 1000  # candidate, band
    fifths = _png(report / "interventions.png")
    row = np.abs(fifths.astype(int) - TAB["orange"]).max(-1) <= 25
    runs = max(int(np.sum(np.diff(r.astype(int)) == 1)) for r in row)  # bars side by side along one row
    rates = [f["rate"] for f in json.loads((report / "report.json").read_text())["interventions"]["by_steps"]]
    assert len(rates) == 5
    # one bar per fifth of the block with interventions (a fifth without any has no bar to see)
    assert sum(r >= 0.02 * max(rates) for r in rates) <= runs <= sum(r > 0 for r in rates), (runs, rates)
    hist = _png(report / "force_hist.png")
    assert _count(hist, TAB["blue"], 30) > 100 and _count(hist, TAB["red"], 30) > 100  # baseline and candidate
    stage_b = _png(report / "stage_b.png")
    assert _count(stage_b, TAB["blue"], 40) > 200  # the baseline's bars (the candidate's may be zero)
    learner = _png(report / "learner.png")
    assert _count(learner, TAB["purple"], 30) > 300  # four curves
