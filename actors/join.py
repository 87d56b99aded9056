"""`hil actor --join ROUTER --credentials FILE`: an actor on another host joins a running block.

The block's launcher (with `block.remote_actors` > 0) wrote FILE (`hil.credentials`); this
host needs the project installed and network reach to ROUTER (the launcher's zenoh router,
`block.router_listen`). The actor keeps its records here (`--out`): episodes/*.mcap,
status.json, its outbox spool. Run the same command again after a crash and it carries on
where its last complete episode left off, as a restarted local actor does.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from hil.config import ConfigError, load_config
from hil.credentials import materialize, read_credentials
from hil.proc import settle_gc, stop_on_signals

__all__ = ["join_main"]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hil actor --join", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--join", required=True, metavar="ROUTER",
                   help="the block's router, e.g. tcp/10.0.0.5:7447 (the launcher prints it)")
    p.add_argument("--credentials", type=Path, required=True, metavar="FILE",
                   help="this actor's join file, DIR/join/r<i>.json of the block (owner-only)")
    p.add_argument("--out", type=Path, default=None,
                   help="folder for this actor's records (default: runs/join-<block>-<actor>)")
    return p


def join_main(argv: list[str]) -> int:
    from hil.actors.process import run_actor
    from hil.transport import open_transport

    args = _parser().parse_args(argv)
    try:
        creds = read_credentials(args.credentials)
    except ValueError as exc:
        print(f"hil actor: {exc}", file=sys.stderr)
        return 2
    actor = creds["actor"]
    logging.basicConfig(level=logging.INFO, format=f"[actor {actor}] %(message)s")
    out = args.out or Path("runs") / f"join-{creds['block']}-{actor}"
    try:
        out.mkdir(parents=True, exist_ok=True)
        keys = materialize(creds, out / "keys")
        (out / "config.toml").write_text(creds["config_toml"])
        cfg = load_config(out / "config.toml", [
            'transport.mode="client"', "transport.listen=[]", f"transport.connect={json.dumps([args.join])}",
            f"transport.keyring={json.dumps(str(keys.resolve()))}", f"transport.run={json.dumps(creds.get('run', ''))}"])
    except (OSError, ConfigError) as exc:
        print(f"hil actor: {exc}", file=sys.stderr)
        return 2
    try:
        transport = open_transport(cfg.transport, principal=f"actor:{actor}")
    except Exception as exc:  # zenoh's own error type: no route, or the router refused the credentials
        print(f"hil actor: cannot join block {creds['block']} at {args.join} (unreachable, or the router refused "
              f"these credentials): {exc}", file=sys.stderr)
        return 2
    stop = stop_on_signals()
    settle_gc()
    print(f"actor {actor} joined block {creds['block']} at {args.join}: {creds['quota']} steps, records in {out}")
    status = run_actor(cfg, actor, out, int(creds["quota"]), int(creds["seed"]), transport=transport, stop=stop,
                       report_records=True)
    print(f"actor {actor}: sent {status['sent_transitions']} transitions in {status['episodes']} episodes"
          + ("" if status["drained"] else "; NOT all persisted by the learner (run the command again)"))
    return 0 if status["drained"] else 3
