"""zenoh's own authentication and access control for a block, under the signatures of
`hil.signing` (verified with eclipse-zenoh 1.10.2 in peer mode, see NOTES.md):

    users.txt   one zenoh user per principal ("actor:a0" → user "actor-a0") with a random
                password, `name:password` per line, in DIR/keys (0600): a peer that cannot
                present one is refused when its link is set up (`transport/auth/usrpwd`)
    ACL         the router's `access_control`: deny by default; declarations flow both
                ways; the router accepts a `put` (ingress) from user U only on the keys U's
                principal may publish (`Keys.published_by`, from the same table as the
                signature check's `Keys.senders`), and forwards one (egress) to U only on the
                keys U's process reads (`Keys.read_by`): an actor host gets nothing of
                another actor

zenoh knows a link's user only on the side that accepted it, so a signed block is a star:
the launcher's session is a zenoh router that accepts every process (as a client) and
enforces the ACL on each client's ingress — the verified set-up (NOTES.md; a full peer
mesh let ACLs deny everything on links a peer had opened itself). A put the ACL denies
raises nothing at the sender, and zenoh 1.x counts ACL denials nowhere a client can read
(they appear only in the router's own trace log): they are not counted. A message that
passes the ACL is still checked for its signature.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path

from hil.keys import Keys

__all__ = ["USERS_FILE", "user_of", "write_users", "read_password", "session_settings"]

USERS_FILE = "users.txt"
_DECLARE = ["declare_subscriber", "declare_queryable", "liveliness_token", "liveliness_query",
            "declare_liveliness_subscriber"]


def user_of(principal: str) -> str:
    return principal.replace(":", "-")


def write_users(folder: Path, principals: list[str]) -> Path:
    """A random password per principal in folder/users.txt (owner-only, never overwritten)."""
    path = Path(folder) / USERS_FILE
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.writelines(f"{user_of(p)}:{secrets.token_hex(16)}\n" for p in principals)
    return path


def read_password(folder: Path, principal: str) -> str:
    user = user_of(principal)
    for line in (Path(folder) / USERS_FILE).read_text().splitlines():
        name, _, password = line.partition(":")
        if name == user:
            return password
    raise ValueError(f"no zenoh user {user!r} in {Path(folder) / USERS_FILE}")


def session_settings(folder: Path, principal: str, block: str, accepting: bool = True) -> dict:
    """zenoh config entries (path → value) for this principal's session of the block: its user,
    and on the accepting side (the block's router) the dictionary of users and the ACL."""
    mine = {"user": user_of(principal), "password": read_password(folder, principal)}
    if not accepting:
        return {"transport/auth/usrpwd": mine}
    users = [line.partition(":")[0] for line in (Path(folder) / USERS_FILE).read_text().splitlines() if line]
    everything = [f"hil/{block}/**"]
    rules = [{"id": "declarations", "messages": _DECLARE, "flows": ["ingress", "egress"], "permission": "allow",
              "key_exprs": everything},
             ]
    subjects, policies = [], []
    for user in users:  # one subject per user (a user in two subjects is not combined by zenoh)
        allowed = ["declarations"]
        principal = user.replace("-", ":", 1)
        keys = Keys(block).published_by(principal)
        if keys:
            rules.append({"id": f"put-{user}", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
                          "key_exprs": keys})
            allowed.append(f"put-{user}")
        readable = Keys(block).read_by(principal)
        if readable:  # what the router forwards to this user: what its process subscribes to, no more
            rules.append({"id": f"get-{user}", "messages": ["put", "delete"], "flows": ["egress"],
                          "permission": "allow", "key_exprs": readable})
            allowed.append(f"get-{user}")
        subjects.append({"id": f"u-{user}", "usernames": [user]})
        policies.append({"rules": allowed, "subjects": [f"u-{user}"]})
    return {"transport/auth/usrpwd": {**mine, "dictionary_file": str(Path(folder) / USERS_FILE)},
            "access_control": {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
                               "policies": policies}}
