"""The block's remote actors: the join files that invite them, who joined, who left.

A remote actor runs on another host (`hil actor --join`), reaches the block through its
authenticating router and keeps its records there; the launcher knows it only by its
heartbeats. One that never joins within `block.join_timeout_s`, or falls silent for
`block.remote_lost_s`, is given up and the block goes on without it.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

from hil.config import HilConfig
from hil.seeds import seed_range

__all__ = ["RemoteRoster"]


class RemoteRoster:
    """The remote actors r0 … r{n-1} of one block (n = `block.remote_actors`; none is the usual case)."""

    def __init__(self, cfg: HilConfig, out: Path, echo: Callable[[str], None], clock: Callable[[], float] = time.monotonic):
        self.cfg, self.out, self.echo, self.clock = cfg, Path(out), echo, clock
        self.names = [f"r{i}" for i in range(cfg.block.remote_actors)]
        self.last_seen: dict[str, float] = {}  # remote actor → when its last heartbeat came (clock s)
        self.gone: set[str] = set()  # remote actors that never joined or left
        self.join_t0 = clock()

    def __bool__(self) -> bool:
        return bool(self.names)

    def invite(self, frozen_config: Path, quota: int, local_actors: int, run_id: str) -> None:
        """A join file per remote actor (DIR/join/r<i>.json, owner-only) and the command to run."""
        if not self.names:
            return
        from hil.credentials import write_credentials

        cfg, frozen = self.cfg, Path(frozen_config).read_text()
        self.join_t0 = self.clock()
        self.echo(f"waiting for {len(self.names)} remote actors (up to {cfg.block.join_timeout_s:.0f} s); the router "
                  f"listens on {cfg.block.router_listen}. On each actor host, with its join file copied there:")
        for j, rid in enumerate(self.names):
            path = write_credentials(self.out / "join" / f"{rid}.json", Path(cfg.transport.keyring), cfg.transport.block,
                                     rid, quota, seed_range("training").seed(local_actors + j, cfg.block.seed), frozen,
                                     run=run_id)
            self.echo(f"  hil actor --join {cfg.block.router_listen.replace('0.0.0.0', '<this host>')} "
                      f"--credentials {path.name} --out runs/{rid}")

    def heard(self, proc: str) -> None:
        """A heartbeat came from `proc` (any process: only remote actors are noted)."""
        if proc not in self.names:
            return
        if proc not in self.last_seen:
            self.echo(f"  remote actor {proc} joined")
        self.last_seen[proc] = self.clock()

    def done(self, beats: dict[str, dict]) -> bool:
        """Every remote actor has sent its final status, left, or never joined in time."""
        now = self.clock()
        for rid in self.names:
            if rid in self.gone or beats.get(rid, {}).get("final"):
                continue
            seen = self.last_seen.get(rid)
            if seen is None and now - self.join_t0 > self.cfg.block.join_timeout_s:
                self.gone.add(rid)
                self.echo(f"  remote actor {rid} did not join within {self.cfg.block.join_timeout_s:.0f} s: the block "
                          f"goes on without it")
            elif seen is not None and now - seen > self.cfg.block.remote_lost_s:
                self.gone.add(rid)
                self.echo(f"  remote actor {rid} left (no heartbeat for {self.cfg.block.remote_lost_s:.0f} s): the "
                          f"block goes on without it")
            else:
                return False
        return True

    def write_statuses(self, beats: dict[str, dict]) -> None:
        """DIR/actors/r<i>/status.json: the final status each sent (their records stay on their hosts)."""
        for rid in self.names:
            status = {**beats.get(rid, {}), "remote": True, "left": rid in self.gone}
            (self.out / "actors" / rid).mkdir(parents=True, exist_ok=True)
            (self.out / "actors" / rid / "status.json").write_text(json.dumps(status, indent=2))
