"""Stage D: the bounded-trial card a PROMOTE writes (DIR/trial-card.toml), and its review.

It fixes the envelope a person would review before any hardware time — workspace,
speed and force, task phases, maximum episodes and interactions, reset and stop owners,
abort thresholds, incident logging (who logs, where, what counts), the rollback checkpoint
(path and SHA-256) and the hashes of the evidence. Its last section, `[review]`, reads
"awaiting review" until the card's reviewer signs the body with `hil trial review`; no command
of hil runs a trial.

The rollback checkpoint is frozen when the block starts (DIR/rollback/): the approved
baseline's policy file, or for the nominal skill a file of the skill, action and controller
settings that define it; `rollback_of` re-hashes it so a report names its own hash.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict
from pathlib import Path

from hil.budgets.card import ExperimentCard
from hil.budgets.owners import OwnerSignature, check_signature, describe, owner_key, sign_digest
from hil.residual import PHASES

__all__ = ["write_trial_card", "freeze_rollback", "rollback_of", "review_trial_card", "trial_review_status",
           "TRIAL_PURPOSE"]

TRIAL_PURPOSE = "bounded-trial-card"
_REVIEW = "[review]"
ROLLBACK_DIR = "rollback"


def _sha(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def freeze_rollback(run_dir: Path, card: ExperimentCard, cfg) -> dict:
    """DIR/rollback/rollback.json: the checkpoint a trial falls back to and its SHA-256, frozen now."""
    folder = Path(run_dir) / ROLLBACK_DIR
    folder.mkdir(parents=True, exist_ok=True)
    path = card.trial.rollback_checkpoint or card.baseline
    if path and Path(path).is_file():
        frozen = folder / Path(path).name
        frozen.write_bytes(Path(path).read_bytes())
        what = f"approved checkpoint {path}"
    else:  # the nominal skill: what defines its actions
        frozen = folder / "nominal-skill.json"
        frozen.write_text(json.dumps({"skill": asdict(cfg.cell.skill), "action": asdict(cfg.cell.action),
                                      "controller": asdict(cfg.cell.controller)}, indent=1, sort_keys=True))
        what = "nominal skill (residual zero): its skill, action and controller settings"
    row = {"checkpoint": str(frozen.relative_to(run_dir)), "describes": what, "sha256": _sha(frozen)}
    (folder / "rollback.json").write_text(json.dumps(row, indent=1))
    return row


def rollback_of(run_dir: Path) -> dict:
    """The frozen rollback checkpoint with its hash recomputed now: `verified` when they agree."""
    f = Path(run_dir) / ROLLBACK_DIR / "rollback.json"
    if not f.is_file():
        return {"checkpoint": "", "describes": "no rollback checkpoint was frozen", "sha256": "", "verified": False}
    row = json.loads(f.read_text())
    target = Path(run_dir) / row["checkpoint"]
    now = _sha(target) if target.is_file() else ""
    return {**row, "verified": bool(now) and now == row["sha256"]}


def write_trial_card(run_dir: Path, card: ExperimentCard, workspace: tuple, candidate: str, rollback: dict,
                     evidence_sha: str) -> Path:
    t, o = card.trial, card.owners
    cand_sha = _sha(Path(candidate)) if candidate and Path(candidate).is_file() else ""
    lines = [
        "# Bounded-trial card proposed by a PROMOTE verdict. Simulation evidence only.",
        "# No hil command executes it; its reviewer signs it with `hil trial review` first.",
        f"from_card = {json.dumps(f'{card.id} v{card.version}')}",
        f"candidate = {json.dumps(candidate)}", f"candidate_sha256 = {json.dumps(cand_sha)}",
        f"evidence_sha256 = {json.dumps(evidence_sha)}", "",
        "[envelope]", f"workspace_lo = {list(workspace[0])}", f"workspace_hi = {list(workspace[1])}",
        f"max_speed_m_s = {t.max_speed_m_s}", f"max_force_n = {t.max_force_n}",
        f"phases = {json.dumps(list(PHASES))}", f"max_episodes = {t.max_episodes}",
        f"max_interactions = {t.max_interactions}", "",
        "[owners]", f"reset = {json.dumps(o.reset)}", f"stop = {json.dumps(o.stop)}", f"safety = {json.dumps(o.safety)}",
        "", "[abort]", f"protective_stops = {t.abort_protective_stops}",
        f"peak_force_events = {t.abort_peak_force_events}", "",
        "[incident_log]", f"logged_by = {json.dumps(t.incident_logger)}", f"where = {json.dumps(t.incident_log)}",
        f"incidents = {json.dumps(list(t.incidents))}", "",
        "[rollback]", f"checkpoint = {json.dumps(rollback['checkpoint'])}", f"sha256 = {json.dumps(rollback['sha256'])}",
        "", _REVIEW, 'status = "awaiting review"', f"reviewer_role = {json.dumps(t.reviewer)}",
        f"reviewer = {json.dumps(getattr(o, t.reviewer))}",
    ]
    path = Path(run_dir) / "trial-card.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _split(path: Path) -> tuple[str, dict]:
    import tomllib

    text = Path(path).read_text()
    cut = text.find("\n" + _REVIEW)
    if cut < 0:
        raise ValueError(f"{path}: no {_REVIEW} section: not a trial card hil wrote")
    return text[:cut + 1], tomllib.loads(text[cut + 1:])["review"]


def review_trial_card(path: Path, role: str, key_file: Path | None = None, demo: bool = False) -> OwnerSignature:
    """Sign the trial card's body (everything above [review]) as its reviewer; rewrites [review]."""
    body, review = _split(path)
    if role != review["reviewer_role"]:
        raise ValueError(f"{path}: the card names the {review['reviewer_role']} owner as its reviewer, not {role}")
    sig = sign_digest(TRIAL_PURPOSE, hashlib.sha256(body.encode()).hexdigest(), role, review["reviewer"],
                      owner_key(role, key_file, demo))
    block = [_REVIEW, 'status = "reviewed"', f"reviewer_role = {json.dumps(role)}",
             f"reviewer = {json.dumps(review['reviewer'])}"] + [f"{k} = {json.dumps(v)}" for k, v in asdict(sig).items()
                                                              if k not in ("role", "name")]
    Path(path).write_text(body + "\n".join(block) + "\n")
    return sig


def trial_review_status(path: Path) -> str:
    """"awaiting review", "reviewed by …", or why the review does not hold (an edited card)."""
    body, review = _split(path)
    if review.get("status") != "reviewed":
        return "awaiting review"
    sig = OwnerSignature(review["reviewer_role"], review["reviewer"], review.get("key", ""), review.get("signed_at", ""),
                         review.get("signs", ""), review.get("signature", ""))
    why = check_signature(TRIAL_PURPOSE, hashlib.sha256(body.encode()).hexdigest(), sig, review["reviewer_role"],
                          review["reviewer"])
    return f"review INVALID: {why}" if why else f"reviewed by {describe(sig)}"
