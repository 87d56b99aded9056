"""`hil vision pretrain | probe`: the frozen frame encoder of vision blocks (hil.vision)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from hil.app.console import progress

__all__ = ["add_vision_commands"]


def _pretrain(args) -> int:
    from hil.config import load_config
    from hil.learner.encoder import PretrainConfig, pretrain_encoder
    from hil.rewards.frames import FrameSet, collect_frames

    cfg = load_config(args.config, args.overrides)
    try:
        pc = PretrainConfig(epochs=args.epochs, keypoints=args.keypoints, pooled=args.pooled, shift_px=args.shift_px,
                            seed=args.seed)
    except ValueError as exc:
        raise SystemExit(f"hil vision pretrain: {exc}") from None
    if args.frames and Path(args.frames).is_file():
        data, source = FrameSet.load(args.frames), str(args.frames)
    else:
        slices = tuple(s for s in args.slices.split(",") if s)
        data = collect_frames(cfg, slices, args.episodes, seed=args.seed, progress=progress("episodes"))
        source = f"collected: {args.episodes} episodes × {','.join(slices)} (seed {args.seed})"
        if args.frames:
            data.save(args.frames)
            source = str(args.frames)
    sha = hashlib.sha256(Path(args.frames).read_bytes()).hexdigest() if args.frames else ""
    _, manifest = pretrain_encoder(data, args.out, pc, source, sha,
                                   progress=progress("epoch", lambda v: f"  reconstruction {v[0]:.5f}"))
    m = manifest["metrics"]
    enc_sha = hashlib.sha256(Path(args.out).read_bytes()).hexdigest()
    print(f"encoder {args.out}: {manifest['features_per_camera']} features per camera from {manifest['frames']} "
          f"frames ({manifest['episodes']} episodes); held-out reconstruction MSE "
          f"{m['held_out_reconstruction_mse']:.5f}, depth probe R² {m['depth_probe_r2']:.3f}\n"
          f"sha256 {enc_sha}  (vision.encoder = \"{args.out}\", vision.encoder_sha256 = \"{enc_sha}\")")
    return 0


def _show(args) -> int:
    from hil.vision import VisionError, load_encoder

    try:
        enc = load_encoder(args.encoder)
    except VisionError as exc:
        raise SystemExit(str(exc)) from None
    print(json.dumps({"file": str(args.encoder), "sha256": enc.sha256, **enc.manifest}, indent=2))
    return 0


def add_vision_commands(sub, add_config_args) -> None:
    from hil.learner.encoder_settings import PretrainConfig

    vision = sub.add_parser("vision", help="the frozen image encoder of vision blocks: pretrain, show",
                            description="Image observations for the policy: the cell's cameras through a frozen "
                                        "encoder pretrained on the cell's own frames (vision.encoder in a config).")
    vsub = vision.add_subparsers(dest="vision_command", required=True, metavar="STEP")
    p = vsub.add_parser("pretrain", help="pretrain and freeze the frame encoder on the cell's frames",
                        description="Train a spatial autoencoder on front and wrist frames (from `hil reward "
                                    "collect`, or collected here from nominal-skill rollouts with action noise), "
                                    "freeze its encoder and write it with a manifest: data, config, held-out "
                                    "reconstruction error and a depth probe (R² of the peg's true height from the "
                                    "frozen features: what the features carry). Prints the file's sha256 for "
                                    "vision.encoder_sha256.")
    add_config_args(p)
    p.add_argument("--out", type=Path, required=True, help="encoder file (.safetensors)")
    p.add_argument("--frames", default="", help="frames from `hil reward collect` (read if it exists, else "
                                                "collected and saved here)")
    p.add_argument("--episodes", type=int, default=20, help="episodes per slice when collecting (default 20)")
    p.add_argument("--slices", default="nominal,tight-offset", help="slices to collect on (default nominal,tight-offset)")
    p.add_argument("--epochs", type=int, default=PretrainConfig.epochs, help=f"default {PretrainConfig.epochs}")
    p.add_argument("--keypoints", type=int, default=PretrainConfig.keypoints,
                   help=f"keypoints per camera: 2 features each (default {PretrainConfig.keypoints})")
    p.add_argument("--pooled", type=int, default=PretrainConfig.pooled,
                   help="also the first convolution's maps averaged over a G×G grid (G·G·16 features per camera): "
                        "keypoints say where things are, these how they are turned (default "
                        f"{PretrainConfig.pooled}: keypoints only)")
    p.add_argument("--shift-px", type=int, default=PretrainConfig.shift_px,
                   help=f"DrQ shifts during pretraining (default {PretrainConfig.shift_px})")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(handler=_pretrain)
    s = vsub.add_parser("show", help="an encoder file's sha256 and manifest",
                        description="Print an encoder file's sha256 and its manifest (JSON).")
    s.add_argument("encoder", type=Path)
    s.set_defaults(handler=_show)
