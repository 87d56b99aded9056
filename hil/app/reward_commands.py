"""`hil reward collect | train | challenge`: data, classifier and its admission verdict."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from hil.app.console import progress

__all__ = ["add_reward_commands"]


def _progress(label: str):
    return progress(label, lambda extra: f"  loss {extra[0]:.4f}")


def _collect(args) -> int:
    from hil.config import load_config
    from hil.rewards.frames import CATEGORIES, collect_training_frames

    cfg = load_config(args.config, args.overrides)
    slices = tuple(s for s in args.slices.split(",") if s)
    if args.episodes < 1 or args.shifted_episodes < 0 or not 0 <= args.camera_shift_mm <= 50:
        print("hil reward collect: --episodes must be ≥ 1, --shifted-episodes ≥ 0 and --camera-shift-mm within "
              "0..50", file=sys.stderr)
        return 2
    data = collect_training_frames(cfg, slices, args.episodes, args.seed, args.shifted_episodes, args.camera_shift_mm,
                                   _progress("episodes"), _progress("episodes, cameras moved"))
    data.save(args.out)
    counts = {c: int((data.category == i).sum()) for i, c in enumerate(CATEGORIES)}
    print(f"{len(data)} labeled frames ({int(data.label.sum())} success) → {args.out}\n  by category: {counts}\n"
          f"  collection: {data.collection}\n  label policy: {data.label_policy}")
    return 0


def _train(args) -> int:
    from hil.config import load_config
    from hil.rewards.classifier import ClassifierInputError, TrainConfig, save_classifier, train_classifier
    from hil.rewards.frames import FrameSet

    cfg = load_config(args.config, args.overrides)
    data = FrameSet.load(args.data)
    tc = TrainConfig(epochs=args.epochs, target_fpr=cfg.reward.target_fpr, seed=args.seed,
                     exclude_categories=tuple(c for c in args.exclude.split(",") if c),
                     shift_px=args.shift_px, jitter=args.jitter, inputs=args.inputs)
    try:
        model, card = train_classifier(data, tc, progress=_progress("epoch"))
    except ClassifierInputError as exc:
        print(f"hil reward train: {exc}", file=sys.stderr)
        return 2
    save_classifier(model, card, args.out)
    h = card.held_out
    print(f"reads {card.inputs}; threshold {card.threshold:.4f} for target FPR {card.target_fpr:.3f}: held-out FPR {h['fpr']:.4f} "
          f"({h['negatives']} negatives), TPR {h['tpr']:.3f} ({h['positives']} positives)\n"
          f"classifier → {args.out} (model card {Path(args.out).with_suffix('.card.json')})")
    return 0


def _challenge(args) -> int:
    from hil.config import load_config
    from hil.rewards.challenge import CHALLENGE_CATEGORIES, build_challenge_set, run_challenge, write_verdict
    from hil.rewards.classifier import load_classifier
    from hil.rewards.frames import FrameSet

    cfg = load_config(args.config, args.overrides)
    model, card = load_classifier(args.classifier)
    if args.set_file and Path(args.set_file).is_file():
        data = FrameSet.load(args.set_file)
    else:
        data = build_challenge_set(cfg, args.episodes, progress=_progress("challenge episodes"))
        if args.set_file:
            data.save(args.set_file)
    try:
        result = run_challenge(model, card.threshold, data, cfg.reward.limits)
    except ValueError as exc:  # a saved set from an older hil, or frames without proprioception
        print(f"hil reward challenge: {exc}", file=sys.stderr)
        return 2
    verdict = write_verdict(args.classifier, result)
    print(f"{'category':<14}{'neg':>6}{'FPR':>8}{'limit':>8}{'pos':>6}{'TPR':>8}{'floor':>8}  pass")
    for name in CHALLENGE_CATEGORIES:
        r = result["categories"][name]
        tpr = f"{r['tpr']:.3f}" if r["tpr"] is not None else "—"
        floor = f"{r['tpr_limit']:.3f}" if r.get("tpr_limit") is not None else "—"
        print(f"{name:<14}{r['negatives']:>6}{r['fpr']:>8.3f}{r['fpr_limit']:>8.3f}{r['positives']:>6}{tpr:>8}{floor:>8}  "
              f"{'yes' if r['pass'] else 'NO'}")
    print(f"{'ADMITTED' if result['admitted'] else 'NOT ADMITTED'} for training blocks → {verdict}")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0 if result["admitted"] else 1


def add_reward_commands(sub, add_config_args) -> None:
    from hil.rewards.settings import CAMERA_SHIFT_MM, CLASSIFIER_INPUTS, SHIFTED_EPISODES, TrainConfig

    reward = sub.add_parser("reward", help="the learned success classifier: collect, train, challenge",
                            description="Labeled frames, the success classifier and its false-positive challenge.")
    rsub = reward.add_subparsers(dest="reward_command", required=True, metavar="STEP")
    c = rsub.add_parser("collect", help="labeled front/wrist frames from nominal-skill rollouts (evaluator labels)",
                       description="Roll the nominal skill out on each slice and save the front and wrist camera "
                                   "frames, each with the independent evaluator's success label and a category "
                                   "(success, reset, partial, near_miss, free, almost), to one .safetensors file "
                                   "for `hil reward train`.")
    add_config_args(c)
    c.add_argument("--out", type=Path, required=True, help="frames file (.safetensors)")
    c.add_argument("--episodes", type=int, default=40, help="episodes per slice (default 40)")
    c.add_argument("--slices", default="nominal,tight,tight-offset")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--shifted-episodes", type=int, default=SHIFTED_EPISODES,
                   help=f"then this many more episodes a slice with both cameras moved from their mounts "
                        f"(default {SHIFTED_EPISODES}; 0 = none): camera-pose randomization")
    c.add_argument("--camera-shift-mm", type=float, default=CAMERA_SHIFT_MM,
                   help=f"how far, at most, on each axis (default {CAMERA_SHIFT_MM:g} mm: the challenge's range)")
    c.set_defaults(handler=_collect)
    t = rsub.add_parser("train", help="train the CNN; threshold for reward.target_fpr on a held-out split",
                       description="Train the success classifier (a small CNN on the front and wrist frames, "
                                   "with the TCP's height by default) on "
                                   "frames from `hil reward collect`, choose its threshold on a held-out split for "
                                   "the config's reward.target_fpr, and write the weights (.safetensors) with a "
                                   "card (.card.json: data hash, threshold, held-out rates per category).")
    add_config_args(t)
    t.add_argument("--data", type=Path, required=True, help="frames from `hil reward collect`")
    t.add_argument("--out", type=Path, required=True, help="classifier file (.safetensors) + .card.json")
    t.add_argument("--epochs", type=int, default=8)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--shift-px", type=int, default=TrainConfig.shift_px,
                   help=f"training augmentation: random shift per camera of up to N px (default {TrainConfig.shift_px}; 0 = none)")
    t.add_argument("--jitter", type=float, default=TrainConfig.jitter,
                   help=f"training augmentation: colour jitter strength (default {TrainConfig.jitter}; 0 = none)")
    t.add_argument("--inputs", choices=CLASSIFIER_INPUTS, default=TrainConfig.inputs,
                   help=f"what the classifier reads (default {TrainConfig.inputs}): the frames alone judge depth by "
                        "how much peg a camera sees, which a moved camera changes; the TCP's height does not move with "
                        "it; the wrist wrench drifts with its tare")
    t.add_argument("--exclude", default="", help="categories left out of training and threshold choice, e.g. near_miss,partial,almost "
                                                 "(to build a deliberately weak classifier)")
    t.set_defaults(handler=_train)
    ch = rsub.add_parser("challenge", help="the false-positive challenge table; admits or refuses the classifier",
                        description="Build the false-positive challenge set (held-out seeds, partial insertions, "
                                    "near misses, the reset pose, and shifted cameras, changed lighting, "
                                    "occlusion and drifted sensors), score the classifier on it and print the "
                                    "false-positive rate per category against its limit and the true-positive rate "
                                    "against reward.limits.min_tpr. Exits 1 when the classifier is refused: "
                                    "a block would not accept it as its reward.")
    add_config_args(ch)
    ch.add_argument("classifier", type=Path)
    ch.add_argument("--episodes", type=int, default=10, help="rollouts per challenge slice (default 10)")
    ch.add_argument("--set-file", default="", help="reuse (or save) the generated challenge frames here")
    ch.add_argument("--json", default="", help="also write the table here")
    ch.set_defaults(handler=_challenge)
