"""`hil card sign|verify|keygen|history` and `hil trial review`: owners' signatures on experiment
cards and trial cards, and the card registry (`hil.budgets.owners`)."""

from __future__ import annotations

import sys
from pathlib import Path

__all__ = ["add_card_commands"]


def _fail(cmd: str, why: str) -> int:
    print(f"hil {cmd}: {why}", file=sys.stderr)
    return 2


def _sign(args) -> int:
    from hil.budgets.card import card_hash, load_card, sign_card_file, signature_problems
    from hil.budgets.owners import describe
    from hil.config import ConfigError

    try:
        sig = sign_card_file(args.card, args.owner, args.key, args.demo)
    except (ConfigError, ValueError, OSError) as exc:
        return _fail("card sign", str(exc))
    card = load_card(args.card)
    print(f"signed {args.card} (v{card.version}, content {card_hash(card)[:12]}) as {describe(sig)}")
    left = signature_problems(card)
    print("every owner has signed this version" if not left else "still needed: " + "; ".join(left))
    return 0


def _verify(args) -> int:
    from hil.budgets.card import CARD_PURPOSE, card_hash, load_card, signature_problems
    from hil.budgets.owners import check_signature, describe
    from hil.config import ConfigError

    try:
        card = load_card(args.card)
    except ConfigError as exc:
        return _fail("card verify", str(exc))
    digest = card_hash(card)
    print(f"{args.card}: card {card.id} v{card.version}, content sha256 {digest}")
    for g in card.signatures:
        why = check_signature(CARD_PURPOSE, digest, g, g.role, getattr(card.owners, g.role, ""))
        print(f"  {'ok     ' if not why else 'INVALID'} {describe(g)}" + (f": {why}" if why else ""))
    left = signature_problems(card)
    for line in left:
        print(f"  missing {line}")
    print("a block may start under this card" if not left else "a block would refuse this card")
    return 0 if not left else 1


def _keygen(args) -> int:
    from hil.budgets.owners import keygen

    try:
        path = keygen(args.owner, args.name)
    except (ValueError, OSError) as exc:
        return _fail("card keygen", str(exc))
    print(f"{args.owner} owner key for {args.name!r}: {path} (private, 0600); its public half is now trusted "
          f"for the {args.owner} role on this machine")
    return 0


def _history(args) -> int:
    from hil.budgets.card import card_hash, load_card
    from hil.budgets.owners import data_dir, earlier_versions

    card = load_card(args.card)
    digest = card_hash(card)
    for h in card.history:
        print(f"v{h.version}: {h.change}" + ("  [after results]" if h.after_results else ""))
    rows = earlier_versions(card.id, digest)
    print(f"registry {data_dir() / 'card-registry.jsonl'}: {len(rows)} earlier version(s) of {card.id} with blocks")
    for v in rows:
        print(f"  v{v['version']} {v['sha256'][:12]}: " + ", ".join(f"{b['block_dir']} {b['verdict']}" for b in v["blocks"]))
    return 0


def _review(args) -> int:
    from hil.budgets.owners import describe
    from hil.budgets.trial import review_trial_card, trial_review_status

    try:
        sig = review_trial_card(args.trial_card, args.owner, args.key, args.demo)
    except (ValueError, OSError, KeyError) as exc:
        return _fail("trial review", str(exc))
    print(f"reviewed {args.trial_card} as {describe(sig)}: {trial_review_status(args.trial_card)}")
    return 0


def add_card_commands(sub) -> None:
    from hil.budgets.owners import OWNER_ROLES

    card = sub.add_parser("card", help="experiment cards: owners' signatures and the card registry",
                          description="Every owner a card names signs its content hash with their own Ed25519 key "
                                      "before any block may run under it; an edited card needs new signatures. "
                                      "Keys and the registry live in $HIL_DATA_DIR (default ~/.local/share/hil).")
    csub = card.add_subparsers(dest="card_command", required=True, metavar="ACTION")
    sign = csub.add_parser("sign", help="sign a card as one of its owners (rewrites its signatures section)",
                           description="Sign the card's content hash (everything but its signatures section) "
                                       "with your Ed25519 key for OWNER's role and write the signature into the "
                                       "card. Prints which owners still have to sign this version.")
    sign.add_argument("card", type=Path)
    sign.add_argument("--owner", required=True, choices=OWNER_ROLES)
    sign.add_argument("--key", type=Path, default=None, help="private key file (default: your newest key for the role)")
    sign.add_argument("--demo", action="store_true", help="sign with the shipped demo key (simulation only; "
                                                         "reports say 'demo key')")
    sign.set_defaults(handler=_sign)
    verify = csub.add_parser("verify", help="check every owner's signature; exit 1 if a block would refuse the card",
                             description="Check each owner's signature on the card's content hash against the "
                                         "keys trusted for that role on this machine; one line per owner. Exits 1 "
                                         "when a block would refuse the card.")
    verify.add_argument("card", type=Path)
    verify.set_defaults(handler=_verify)
    keygen = csub.add_parser("keygen", help="make an owner key pair and trust it for that role on this machine",
                             description="Make an Ed25519 key pair for an owner role: the private key in "
                                         "$HIL_DATA_DIR/keys (mode 0600), the public half added to this machine's "
                                         "trusted keys for that role.")
    keygen.add_argument("--owner", required=True, choices=OWNER_ROLES)
    keygen.add_argument("--name", required=True, help="the owner's name, as cards name them")
    keygen.set_defaults(handler=_keygen)
    hist = csub.add_parser("history", help="the card's recorded changes and its earlier versions' blocks",
                           description="Print the card's history section and, from this machine's card registry, "
                                       "every earlier version of the same card id with the blocks it ran and "
                                       "their verdicts.")
    hist.add_argument("card", type=Path)
    hist.set_defaults(handler=_history)

    trial = sub.add_parser("trial", help="bounded-trial cards (written by a PROMOTE)",
                           description="Review a bounded-trial card: its reviewer signs the body; until then it "
                                       "reads 'awaiting review'. No hil command runs a trial.")
    tsub = trial.add_subparsers(dest="trial_command", required=True, metavar="ACTION")
    review = tsub.add_parser("review", help="sign DIR/trial-card.toml as its reviewer",
                             description="Sign a PROMOTE's bounded-trial card (DIR/trial-card.toml) as the reviewer "
                                         "the card names; until then the trial card reads 'awaiting review'.")
    review.add_argument("trial_card", type=Path)
    review.add_argument("--owner", required=True, choices=OWNER_ROLES)
    review.add_argument("--key", type=Path, default=None, help="private key file (default: your newest key for the role)")
    review.add_argument("--demo", action="store_true", help="sign with the shipped demo key (simulation only)")
    review.set_defaults(handler=_review)
