"""Stage D: the bounded-trial card a PROMOTE writes (DIR/trial-card.toml).

It fixes the envelope a person would review before any hardware time — workspace,
speed and force, task phases, maximum episodes and interactions, reset and stop owners,
abort thresholds, the rollback checkpoint (path and SHA-256) and the hashes of the
evidence. `approved_by` is empty until a person signs it; no command of hil runs it.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from hil.budgets.card import ExperimentCard
from hil.residual import PHASES

__all__ = ["write_trial_card", "rollback_of"]


def rollback_of(card: ExperimentCard, config_sha: str) -> dict:
    """The rollback checkpoint: the card's, else the approved baseline (a file, or the nominal skill)."""
    path = card.trial.rollback_checkpoint or card.baseline
    if path and Path(path).is_file():
        return {"checkpoint": path, "sha256": hashlib.sha256(Path(path).read_bytes()).hexdigest()}
    return {"checkpoint": "nominal skill (residual zero) of the frozen config", "sha256": config_sha}


def write_trial_card(run_dir: Path, card: ExperimentCard, workspace: tuple, candidate: str, rollback: dict,
                     evidence_sha: str) -> Path:
    t, o = card.trial, card.owners
    cand_sha = hashlib.sha256(Path(candidate).read_bytes()).hexdigest() if candidate and Path(candidate).is_file() else ""
    lines = [
        "# Bounded-trial card proposed by a PROMOTE verdict. Simulation evidence only.",
        "# No hil command executes it; a person must review and sign `approved_by` first.",
        f"from_card = {json.dumps(f'{card.id} v{card.version}')}",
        f"candidate = {json.dumps(candidate)}", f"candidate_sha256 = {json.dumps(cand_sha)}",
        f"evidence_sha256 = {json.dumps(evidence_sha)}", "approved_by = []", "",
        "[envelope]", f"workspace_lo = {list(workspace[0])}", f"workspace_hi = {list(workspace[1])}",
        f"max_speed_m_s = {t.max_speed_m_s}", f"max_force_n = {t.max_force_n}",
        f"phases = {json.dumps(list(PHASES))}", f"max_episodes = {t.max_episodes}",
        f"max_interactions = {t.max_interactions}", "",
        "[owners]", f"reset = {json.dumps(o.reset)}", f"stop = {json.dumps(o.stop)}", f"safety = {json.dumps(o.safety)}",
        "", "[abort]", f"protective_stops = {t.abort_protective_stops}",
        f"peak_force_events = {t.abort_peak_force_events}", "",
        "[rollback]", f"checkpoint = {json.dumps(rollback['checkpoint'])}", f"sha256 = {json.dumps(rollback['sha256'])}",
    ]
    path = Path(run_dir) / "trial-card.toml"
    path.write_text("\n".join(lines) + "\n")
    return path
