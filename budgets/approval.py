"""Approval by hash: the card's baseline policy file, checked before anything runs.

A card names its approved baseline (`baseline`, a policy file) and, for an action-chunking
checkpoint, must name its sha256 too (`baseline_sha256`). `approve_baseline` refuses, in one
line, a file that is missing, whose hash is not the approved one, that has no manifest,
whose chunk size or execution horizon is invalid, whose observation layout is not the
cell's, or whose manifest names demos that are absent or changed. It returns the block's
config with the checkpoint as the base under the residual and its demos as the block's demos
(the approved dataset), and the record of what was approved (OUT/baseline.json): the report
names the baseline from it as "approved checkpoint <file> (sha256 …)".
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from hil.config import HilConfig
from hil.rewards.classifier import file_sha256

__all__ = ["approve_baseline", "demos_of", "BASELINE_FILE", "ApprovalError"]

BASELINE_FILE = "baseline.json"


class ApprovalError(ValueError):
    """The card's baseline cannot be used: one line saying why."""


def demos_of(checkpoint: str | Path, manifest: dict) -> Path:
    """The demo folder a checkpoint's manifest names: relative paths are from the checkpoint's folder."""
    named = Path(manifest.get("demos", ""))
    return named if named.is_absolute() else Path(checkpoint).parent / named


def approve_baseline(card, cfg: HilConfig) -> tuple[HilConfig, dict]:
    """(the block's config, the approval record) for the card's baseline; ApprovalError otherwise."""
    from hil.actors.build import check_chunk_layout, chunk_execution_of
    from hil.chunking import is_chunk_policy, load_chunk_policy
    from hil.codec import CodecError
    from hil.learner.demos import data_hash, demo_files

    if not card.baseline:
        return cfg, {"kind": "skill", "label": "the nominal skill"}
    path = Path(card.baseline)
    if not path.is_file():
        raise ApprovalError(f"baseline {path}: no such file")
    sha = file_sha256(path)
    if card.baseline_sha256 and sha != card.baseline_sha256.lower():
        raise ApprovalError(f"baseline {path}: sha256 {sha[:16]}… is not the approved {card.baseline_sha256[:16]}… "
                            "(the file changed since the card approved it)")
    if not is_chunk_policy(path):
        return cfg, {"kind": "policy", "file": str(path), "sha256": sha, "approved_by_hash": bool(card.baseline_sha256),
                     "label": f"policy file {path} (sha256 {sha[:16]}…)"}
    if not card.baseline_sha256:
        raise ApprovalError(f"baseline {path} is an action-chunking checkpoint: the card must approve it by "
                            f"baseline_sha256 (this file's is {sha})")
    try:
        _, manifest = load_chunk_policy(path)
        check_chunk_layout(str(path), manifest)
        execution = chunk_execution_of(cfg, manifest)
    except (CodecError, ValueError) as exc:
        raise ApprovalError(f"baseline {exc}" if str(path) in str(exc) else f"baseline {path}: {exc}") from None
    demos = demos_of(path, manifest)
    try:
        files = demo_files(demos)
    except FileNotFoundError:
        raise ApprovalError(f"baseline {path}: its manifest names demos at {demos}, and there are none") from None
    found = data_hash(files)
    if found != manifest.get("data_hash"):
        raise ApprovalError(f"baseline {path}: the demos at {demos} are not the ones it was trained on "
                            f"(data hash {found[:12]}, manifest {str(manifest.get('data_hash'))[:12]})")
    actor = replace(cfg.actor, residual_base="act", base_checkpoint=str(path))
    block = replace(cfg.block, demos=str(demos))  # the approved dataset: the learner's demos and the arms'
    record = {"kind": "act", "file": str(path), "sha256": sha, "approved_by_hash": True, "chunk": execution.chunk,
              "horizon": execution.horizon, "ensemble": execution.ensemble, "demos": str(demos),
              "data_hash": manifest["data_hash"], "action_semantics": manifest.get("action_semantics", {}),
              "metrics": manifest.get("metrics", {}), "label": f"approved checkpoint {path} (sha256 {sha[:16]}…)"}
    return replace(cfg, actor=actor, block=block), record
