"""Identity from the key, not the payload: every field of a message that names a principal
must be the principal that signed it (or follow from it), checked once, where a signed
transport verifies what it receives (`hil.signing`).

    transitions/<a>, state/<a>   payload `actor`            = a, the signer's id (actor:<a>)
    freeze                       payload `actor`            = the signer's id (actor:<a>)
    events/<a>                   the record's `actor`       = a (charges, authority, resets; every
                                                              StepCharge of a group too)
    operator/<a>                 payload `sender`           = "op-<a>" (operator:<a> or safety:<a>)
    health/<proc>                payload `proc`             = <proc>
    halt                         payload `by`               = the signer (keeper or launcher)

Without it a principal allowed on its own key could name another in the payload: actor a1's
key, signing a batch on transitions/a1 that says "a0", had the learner file a1's rows as
a0's (and drop a0's real ones as duplicates). Acks, checkpoints and the keeper's word name
no principal. A payload whose header cannot be read is left to its decoder, which refuses it.
"""

from __future__ import annotations

import json
import re

from hil.codec import CodecError, safetensors_metadata

__all__ = ["claimed_identity_problem"]

_CHUNK = re.compile(r"hil/[^/]+/([^/]+)(?:/([^/]+))?$")


def _meta(payload: bytes) -> dict | None:
    try:
        meta = json.loads(safetensors_metadata(payload).get("meta", "{}"))
    except (CodecError, ValueError, TypeError, AttributeError):
        return None
    return meta if isinstance(meta, dict) else None


def claimed_identity_problem(principal: str, key: str, payload: bytes) -> str:
    """'' when every principal the payload names is the signer's own; else what is claimed."""
    m = _CHUNK.match(key)
    if m is None:
        return ""
    kind, last = m.group(1), m.group(2) or ""
    ident = principal.partition(":")[2]
    meta = _meta(payload)
    if meta is None:
        return ""
    claims: list[tuple[str, object, str]] = []  # (field, claimed, expected)
    if kind in ("transitions", "state"):
        claims.append(("actor", meta.get("actor"), last))
    elif kind == "freeze":
        claims.append(("actor", meta.get("actor"), ident))
    elif kind == "events":
        record = meta.get("record")
        if isinstance(record, dict):
            claims.append(("actor", record.get("actor"), last))
            for row in record.get("charges") or ():
                claims.append(("charges.actor", row.get("actor") if isinstance(row, dict) else row, last))
    elif kind == "operator":
        claims.append(("sender", meta.get("sender"), f"op-{last}"))
    elif kind == "health":
        claims.append(("proc", meta.get("proc"), last))
    elif kind == "halt":
        claims.append(("by", meta.get("by"), principal))
    for name, claimed, expected in claims:
        if claimed is not None and claimed != expected:
            return f"{principal} signed {name}={claimed!r} on {key} (its key allows {expected!r})"
    return ""
