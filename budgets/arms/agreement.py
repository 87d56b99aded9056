"""The dataset arm's check that demo rows are what the actor sees: the loader's features against
the ones the actor computes from the same recorded states."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hil.config import HilConfig

__all__ = ["observation_agreement"]


def observation_agreement(run_dir: Path, cfg: HilConfig, episodes: int = 5) -> dict:
    """Demo rows as the loader builds them against the features the actor computes from the same
    recorded states (a fresh skill walks each episode): mismatched rows per field. The two must
    agree in every field, or a policy trained on demos sees at run time what it never saw."""
    from hil.actors.build import base_source, demo_base_actions
    from hil.actors.compose import policy_obs
    from hil.learner.demos import demo_files, load_demo_transitions
    from hil.records import read_episode
    from hil.residual import alpha_at, residual_equivalent

    folder = Path(cfg.block.demos) if cfg.block.demos else Path(run_dir) / "demos"
    files = demo_files(folder)[:episodes]
    horizon = cfg.cell.max_episode_steps if cfg.actor.episode_clock else 0
    residual = cfg.actor.mode == "residual"
    rows = load_demo_transitions(files, cfg.actor.mode, cfg.actor.residual_alpha, horizon,
                                 base_actions=demo_base_actions(cfg))
    s_dim = len(read_episode(files[0])[0][0]["obs"])
    fields = {"state": slice(0, s_dim)}
    if residual:
        fields |= {"base action": slice(s_dim, s_dim + 4), "phase one-hot": slice(s_dim + 4, s_dim + 8)}
    if horizon:
        fields["episode clock"] = slice(-1, None)
    mismatched = {k: 0 for k in (*fields, "action label")}
    i = 0
    for f in files:
        base = base_source(cfg, deadline_s=float("inf"))  # the block's own base (skill or ACT), walked afresh
        base.reset()
        for t, s in enumerate(read_episode(f)[0]):
            b = base(np.asarray(s["obs"], np.float32))
            mine = policy_obs(np.asarray(s["obs"], np.float32), b, residual, t / horizon if horizon else None)
            for k, cut in fields.items():
                mismatched[k] += not np.allclose(mine[cut], rows["obs"][i][cut], atol=1e-5)
            # the actor labels a step with the proposal before Π_C (hil.actors.loop)
            label = (residual_equivalent(np.asarray(s["proposal"]), b.action,
                                         alpha_at(cfg.actor.residual_alpha, b.phase_index))
                     if residual else np.asarray(s["sent"], np.float32))
            mismatched["action label"] += not np.allclose(label, rows["action"][i], atol=1e-5)
            i += 1
    return {"rows": i, "episodes": len(files), "mismatched_rows": mismatched,
            "agree": i > 0 and not any(mismatched.values())}
