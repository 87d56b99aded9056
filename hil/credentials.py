"""What an actor on another host needs to join a block, in one owner-only file.

`hil block run` with `block.remote_actors = N` writes DIR/join/r<i>.json (0600) per remote
actor: the block id, the actor's id, quota and seed, the block's frozen config, the actor's
Ed25519 signing key and zenoh password, and every principal's public key. Whoever holds the
file can act as that actor and nothing more: the router's ACL and the signature checks bind it
to `actor:r<i>`'s keys. Carry it to the actor's host by a channel you trust (scp), delete it
after the block.

`materialize` turns the file back into a keyring folder (`hil.signing`, `hil.zenoh_auth`)
and a frozen config on the actor's host.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from hil.signing import PUBLIC_FILE, key_file
from hil.zenoh_auth import USERS_FILE, read_password, user_of

__all__ = ["write_credentials", "read_credentials", "materialize"]

_FIELDS = ("block", "actor", "quota", "seed", "config_toml", "signing_key", "zenoh_password", "public")


def _private_write(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(path, 0o600)


def write_credentials(path: Path, keyring: Path, block: str, actor: str, quota: int, seed: int,
                      config_toml: str, run: str = "") -> Path:
    """The join file of `actor` from the block's keyring folder (owner-only), for this run."""
    principal = f"actor:{actor}"
    data = {"block": block, "actor": actor, "quota": int(quota), "seed": int(seed), "config_toml": config_toml,
            "run": run,
            "signing_key": key_file(keyring, principal).read_text().strip(),
            "zenoh_password": read_password(keyring, principal),
            "public": json.loads((Path(keyring) / PUBLIC_FILE).read_text())}
    path = Path(path)
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    _private_write(path, json.dumps(data, indent=1))
    return path


def read_credentials(path: Path) -> dict:
    """The join file's fields; ValueError naming what is wrong with it."""
    try:
        data = json.loads(Path(path).read_text())
    except OSError as exc:
        raise ValueError(f"cannot read credentials {path}: {exc.strerror}") from None
    except ValueError as exc:
        raise ValueError(f"credentials {path} are not JSON: {exc}") from None
    missing = [k for k in _FIELDS if not isinstance(data, dict) or k not in data]
    if missing:
        raise ValueError(f"credentials {path} lack {missing}: not a join file written by `hil block run`")
    if Path(path).stat().st_mode & 0o077:
        raise ValueError(f"credentials {path} are readable by others (mode {oct(Path(path).stat().st_mode & 0o777)}): "
                         f"chmod 600 it first")
    return data


def materialize(creds: dict, folder: Path) -> Path:
    """A keyring folder holding only this actor's secrets and the block's public keys."""
    folder = Path(folder)
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    principal = f"actor:{creds['actor']}"
    _private_write(key_file(folder, principal), creds["signing_key"] + "\n")
    _private_write(folder / USERS_FILE, f"{user_of(principal)}:{creds['zenoh_password']}\n")
    (folder / PUBLIC_FILE).write_text(json.dumps(creds["public"], indent=1))
    return folder
