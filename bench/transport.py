"""Transport figures over real zenoh processes on loopback (peer mode, explicit endpoints).

1. latency: interleaved rounds of raw TCP (length-prefixed frames: the floor of this machine)
   and zenoh. 4 actor processes publish 25-transition batches at 40 Hz each; the learner side
   (this process: decode + de-duplicate + replay insert) records sent→ingested latency
   p50/p99. Each actor also writes its transitions to an MCAP file; received counts are
   checked against those files (loss must be zero).
2. ingest: the same 4 processes flood 100-transition batches; transitions/s ingested; then a
   block's bus with 1, 2, 4 and 8 flooding actors.
   Both also over the signed bus (`hil.signing`: Ed25519 per message), and over a block's
   bus as a launcher runs it ("star": signed, every process a client of the launcher's
   authenticating router, which runs in a process of its own), interleaved in the same
   rounds: the cost of each as a ratio.
3. checkpoint swap: this process publishes policies of ~0.3 MB and ~3 MB; an actor-side
   process polls its PolicySlot (as at every step boundary) and reports publish→swap latency.

    python bench/transport.py [--seconds 5] [--rounds 3] [--json out.json]     (HIL_BENCH_SHM=0: TCP only, no shared memory)
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import socket
import struct
import subprocess
import threading
import sys
import tempfile
import time
from pathlib import Path

import hil  # noqa: F401
import numpy as np

from hil.transport import free_ports
from hil.config import TransportConfig
from hil.keys import Keys
from hil.messages import CheckpointMessage, TransitionBatch
from hil.proc import settle_gc
from hil.records import EpisodeWriter, StepRecord, read_episode
from hil.transport import ZenohTransport

BLOCK = "bench"
D, A = 25, 4


SHM = os.environ.get("HIL_BENCH_SHM", "1") == "1"
LOW_LATENCY = os.environ.get("HIL_BENCH_LOWLATENCY", "0") == "1"


def _transport(me: str, endpoints: dict[str, str], signed: bool = False, star: bool = False):
    ring = os.environ.get("HIL_BENCH_KEYRING", "")  # the block's keys and users, as a launcher makes them
    principal = "learner" if me == "learner" else f"actor:{me}"
    if star:  # a client of the block's router (its user and password; the router holds the ACL)
        tr = ZenohTransport(TransportConfig(mode="client", connect=(endpoints["router"],), shared_memory=SHM,
                                            block=BLOCK, keyring=ring), principal)
    else:
        tr = ZenohTransport(TransportConfig(listen=(endpoints[me],), shared_memory=SHM, low_latency=LOW_LATENCY,
                                            connect=tuple(v for k, v in endpoints.items() if k != me)))
    if not signed:
        return tr
    from hil.signing import SignedTransport, load_signer, load_verifier

    return SignedTransport(tr, load_signer(ring, principal), load_verifier(ring), Keys(BLOCK).senders)


def _split(phase: str) -> tuple[str, bool, bool]:
    """(base phase, signed, star): "signed"/"signed-ingest" over the signed peer mesh, "star"/
    "star-ingest" as a launcher's block runs — signed, through its authenticating router."""
    return {"signed": ("latency", True, False), "signed-ingest": ("ingest", True, False),
            "star": ("latency", True, True), "star-ingest": ("ingest", True, True)}.get(phase, (phase, False, False))


def _batch(actor: str, seq: int, n: int, episode: int, first_step: int) -> TransitionBatch:
    rng = np.random.default_rng(seq)
    z = np.zeros(n, np.uint8)
    return TransitionBatch(actor, seq, 0, rng.normal(size=(n, D)).astype(np.float32),
                           rng.normal(size=(n, D)).astype(np.float32), rng.uniform(-1, 1, (n, A)).astype(np.float32),
                           rng.normal(size=n).astype(np.float32), z, z, z, z, np.full(n, episode, np.int64),
                           np.arange(first_step, first_step + n, dtype=np.int64), sent_at=time.time())


def _raw_sender(endpoint: str):
    """The floor: a plain TCP connection to the receiver, frames prefixed with their length."""
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
    sock = socket.create_connection((host, int(port)))
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return sock, lambda key, payload: sock.sendall(struct.pack("<I", len(payload)) + payload)


def actor_main(name: str, endpoints: dict[str, str], phase: str, seconds: float, out: Path) -> None:
    settle_gc()  # as the actor process does
    tag = phase  # the MCAP file's name
    phase, signed, star = _split(phase)
    if phase == "raw":
        sock, publish = _raw_sender(endpoints["raw"])
        tr = None
    else:
        tr = _transport(name, endpoints, signed, star)
        publish = tr.publish
    keys = Keys(BLOCK)
    time.sleep(1.5)  # let the mesh connect
    seq = 0
    try:
        if phase in ("latency", "raw"):
            writer = EpisodeWriter(out / f"{name}-{tag}.mcap")
            step = 0
            t_end = time.monotonic() + seconds
            next_t = time.monotonic()
            while time.monotonic() < t_end:
                seq += 1
                for i in range(25):  # record first, as the actor does, then stamp and publish
                    writer.write_step(StepRecord(name, 1, step + i, (step + i) * 0.1, [], [], [], [], [], [], [], [],
                                                 [], "", False, "policy", 0.0, {}, False, False, False, "", 0.0, 0))
                publish(keys.transitions(name), _batch(name, seq, 25, 1, step).to_bytes())
                step += 25
                next_t += 1 / 40
                time.sleep(max(0.0, next_t - time.monotonic()))
            writer.close()
        elif phase == "ingest":
            payloads = [_batch(name, s + 1, 100, 2, s * 100).to_bytes() for s in range(int(seconds * 100))]
            for p in payloads:
                tr.publish(keys.transitions(name), p)
        elif phase == "swap":
            from hil.actors.slot import PolicySlot

            arch = json.loads(sys.argv[-1])
            slot = PolicySlot(arch["obs_dim"], arch["act_dim"], 64 << 20)
            tr.subscribe(keys.checkpoints, slot.inbox)
            t_end = time.monotonic() + seconds
            while time.monotonic() < t_end:
                slot.swap_if_newer()
                time.sleep(0.001)  # a control-step boundary every millisecond in sim
            print(json.dumps([lat for _, lat in slot.swaps]))
        time.sleep(1.0)
    finally:
        if tr is not None:
            tr.close()
        else:
            sock.close()


class _RawReceiver:
    """Accepts the raw senders; one reader thread per connection puts (key, payload) into the
    inbox, as a zenoh subscriber callback does, so both paths end in the same queue and loop."""

    def __init__(self, endpoint: str, inbox: queue.Queue) -> None:
        host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
        self._server = socket.create_server((host, int(port)))
        self._inbox = inbox
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self._server.accept()
            except OSError:
                return
            threading.Thread(target=self._read, args=(conn,), daemon=True).start()

    def _read(self, conn: socket.socket) -> None:
        f = conn.makefile("rb")
        while (head := f.read(4)) and len(head) == 4:
            self._inbox.put(("raw", f.read(struct.unpack("<I", head)[0])))
        conn.close()

    def close(self) -> None:
        self._server.close()


def _spawn(name, endpoints, phase, seconds, out, extra=()):
    return subprocess.Popen([sys.executable, __file__, "--role", name, "--phase", phase, "--seconds", str(seconds),
                             "--endpoints", json.dumps(endpoints), "--out", str(out), *extra],
                            stdout=subprocess.PIPE, text=True)


def learner_side(phase: str, seconds: float, out: Path, n_actors: int = 4) -> dict:
    from hil.learner.replay import ReplayStore

    actors = [f"a{i}" for i in range(n_actors)]
    names = ["learner", *actors, "raw"]  # "raw": the raw-TCP receiver's port
    endpoints = {n: f"tcp/127.0.0.1:{p}" for n, p in zip(names, free_ports(len(names)))}
    inbox: queue.Queue = queue.Queue()
    tag = phase
    base, signed, star = _split(phase)
    router = None
    if phase == "raw":
        tr = _RawReceiver(endpoints["raw"], inbox)
    else:
        endpoints.pop("raw")  # zenoh peers connect to every endpoint they are given
        if star:  # the launcher's router, in a process of its own as a block's launcher holds it (one more hop)
            endpoints = {"router": endpoints["learner"]}
            router = _spawn("router", endpoints, "router", seconds + 30, out)
            router.stdout.readline()  # "listening": its endpoint is up
        tr = _transport("learner", endpoints, signed, star)
        tr.subscribe(Keys(BLOCK).all_transitions, inbox)
    settle_gc()  # as the learner process does
    store = ReplayStore(D, A, 2_000_000)
    procs = [_spawn(n, endpoints, tag, seconds, out) for n in actors]
    latencies, first, last, sent_expected = [], None, None, 0
    deadline = time.monotonic() + seconds + 30
    try:
        while time.monotonic() < deadline:
            try:
                _, payload = inbox.get(timeout=0.5)
            except queue.Empty:
                if all(p.poll() is not None for p in procs):
                    break
                continue
            b = TransitionBatch.from_bytes(payload, D, A)
            store.ingest(b)
            now = time.time()
            latencies.append(now - b.sent_at)
            first = first or now
            last = now
    finally:
        for p in procs:
            p.wait(timeout=60)
        tr.close()
        if router is not None:
            router.terminate()
            router.wait(timeout=30)
    lat = np.array(latencies) * 1e3
    result = {"phase": tag, "received": store.received, "duplicates": store.duplicates,
              "bus_refused": sum(tr.counts().values()) if signed else 0}
    if base in ("latency", "raw"):
        mcap_steps = sum(len(read_episode(f)[0]) for f in out.glob(f"a*-{tag}.mcap"))
        steady = lat[len(lat) // 10:]  # after the first 10 %: links and routes are up
        result |= {"steady_p50_ms": float(np.percentile(steady, 50)), "steady_p99_ms": float(np.percentile(steady, 99)),
                   "first_ms": [float(x) for x in lat[:5]]}
        result |= {"latencies_ms": steady, "p50_ms": float(np.percentile(lat, 50)), "p99_ms": float(np.percentile(lat, 99)),
                   "max_ms": float(lat.max()), "mcap_steps": mcap_steps, "lost": mcap_steps - store.received}
    else:
        sent_expected = n_actors * int(seconds * 100) * 100
        result |= {"transitions_per_s": store.received / max(1e-9, last - first), "expected": sent_expected,
                   "lost": sent_expected - store.received}
    return result


def swap_side(hidden: list[int], seconds: float, out: Path) -> dict:
    from hil.policy import PolicyNet

    net = PolicyNet(D, A, tuple(hidden))
    size = sum(v.nbytes for v in net.weights().values())
    endpoints = {n: f"tcp/127.0.0.1:{p}" for n, p in zip(["learner", "a0"], free_ports(2))}
    tr = _transport("learner", endpoints)
    proc = _spawn("a0", endpoints, "swap", seconds + 3, out, extra=[json.dumps(net.architecture())])
    time.sleep(2.5)
    n = 0
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        n += 1
        tr.publish(Keys(BLOCK).checkpoints, CheckpointMessage(n, net.architecture(), net.weights(),
                                                              published_at=time.time()).to_bytes())
        time.sleep(0.1)
    stdout, _ = proc.communicate(timeout=60)
    tr.close()
    lat = np.array(json.loads(stdout.strip().splitlines()[-1])) * 1e3
    lat = lat if lat.size else np.array([np.nan])  # none swapped: report NaN, not a crash
    return {"megabytes": size / 1e6, "published": n, "swapped": int(np.isfinite(lat).sum()),
            "p50_ms": float(np.percentile(lat, 50)), "p99_ms": float(np.percentile(lat, 99))}


def latency_rounds(n_rounds: int, seconds: float, out: Path) -> tuple[dict, list[dict]]:
    """Interleaved rounds, raw TCP then zenoh, so both see the same machine noise: the ratio
    is the figure that means something on a shared VM; the raw p99 is this machine's floor.
    Returns the pooled latency figures (ms) and each round's result."""
    rounds: dict[str, list[dict]] = {"raw": [], "latency": [], "signed": [], "star": []}
    for k in range(n_rounds):
        for phase in ("raw", "latency", "signed", "star"):
            (out / f"r{k}").mkdir(exist_ok=True)
            r = learner_side(phase, seconds, out / f"r{k}")
            rounds[phase].append(r)
            print(f"round {k + 1} {({'raw': 'raw TCP', 'latency': 'zenoh  ', 'star': 'star   '}).get(phase, 'signed ')}: p50 {r['p50_ms']:.2f} ms, "
                  f"p99 {r['p99_ms']:.2f} ms, max {r['max_ms']:.1f} ms; received {r['received']} vs MCAP steps "
                  f"{r['mcap_steps']} (lost {r['lost']})", flush=True)
    pooled = {ph: np.concatenate([r["latencies_ms"] for r in rs]) for ph, rs in rounds.items()}
    q = {ph: (float(np.percentile(v, 50)), float(np.percentile(v, 99))) for ph, v in pooled.items()}
    lat = {"zenoh_p50_ms": q["latency"][0], "zenoh_p99_ms": q["latency"][1], "raw_p50_ms": q["raw"][0],
           "raw_p99_ms": q["raw"][1], "p99_ratio": q["latency"][1] / q["raw"][1],
           "signed_p50_ms": q["signed"][0], "signed_p99_ms": q["signed"][1],
           "signed_over_zenoh_p99": q["signed"][1] / q["latency"][1],
           "star_p50_ms": q["star"][0], "star_p99_ms": q["star"][1], "star_over_zenoh_p99": q["star"][1] / q["latency"][1],
           "lost": sum(r["lost"] for rs in rounds.values() for r in rs)}
    print(f"latency (4 actors x 40 batches/s x 25 transitions, {n_rounds} rounds pooled, sent→ingested): "
          f"zenoh p50 {lat['zenoh_p50_ms']:.2f} / p99 {lat['zenoh_p99_ms']:.2f} ms; raw TCP p50 {lat['raw_p50_ms']:.2f} / "
          f"p99 {lat['raw_p99_ms']:.2f} ms; p99 ratio zenoh/raw {lat['p99_ratio']:.2f}; lost {lat['lost']}")
    print(f"signed bus (Ed25519 per message): p50 {lat['signed_p50_ms']:.2f} / p99 {lat['signed_p99_ms']:.2f} ms; "
          f"p99 signed/unsigned {lat['signed_over_zenoh_p99']:.2f}")
    print(f"a block's bus (signed, through the authenticating router): p50 {lat['star_p50_ms']:.2f} / p99 "
          f"{lat['star_p99_ms']:.2f} ms; p99 star/unsigned mesh {lat['star_over_zenoh_p99']:.2f}")
    per_round = [{k: v for k, v in r.items() if k != "latencies_ms"} for rs in rounds.values() for r in rs]
    return lat, per_round


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--rounds", type=int, default=3, help="interleaved raw-TCP / zenoh latency rounds")
    ap.add_argument("--json", default=None)
    ap.add_argument("--role", default="main")
    ap.add_argument("--phase", default="")
    ap.add_argument("--endpoints", default="{}")
    ap.add_argument("--out", default="")
    args, _ = ap.parse_known_args()
    if args.role == "router":  # the launcher's side of a block's bus: its zenoh router, nothing else
        router = ZenohTransport(TransportConfig(mode="router", listen=(json.loads(args.endpoints)["router"],),
                                                shared_memory=SHM, block=BLOCK,
                                                keyring=os.environ["HIL_BENCH_KEYRING"]), "launcher")
        print("listening", flush=True)
        try:
            time.sleep(args.seconds)
        finally:
            router.close()
        return
    if args.role != "main":
        actor_main(args.role, json.loads(args.endpoints), args.phase, args.seconds, Path(args.out))
        return
    out = Path(tempfile.mkdtemp(prefix="hil-bench-"))
    from hil.signing import block_principals, generate_block_keys

    from hil.zenoh_auth import write_users

    principals = block_principals([f"a{i}" for i in range(8)])
    os.environ["HIL_BENCH_KEYRING"] = str(generate_block_keys(out / "keys", principals))
    write_users(out / "keys", principals)
    lat, per_round = latency_rounds(args.rounds, args.seconds, out)
    ing = learner_side("ingest", 2.0, out)
    print(f"ingest (4 actors flooding 100-transition batches): {ing['transitions_per_s']:.0f} transitions/s decoded, "
          f"de-duplicated and stored; received {ing['received']}/{ing['expected']} (lost {ing['lost']})")
    signed_ing = learner_side("signed-ingest", 2.0, out)
    print(f"ingest, signed bus: {signed_ing['transitions_per_s']:.0f} transitions/s "
          f"({signed_ing['transitions_per_s'] / ing['transitions_per_s']:.2f} of unsigned); received "
          f"{signed_ing['received']}/{signed_ing['expected']}, refused {signed_ing['bus_refused']}")
    star_ing = learner_side("star-ingest", 2.0, out)
    print(f"ingest, a block's bus (signed, via the router): {star_ing['transitions_per_s']:.0f} transitions/s "
          f"({star_ing['transitions_per_s'] / ing['transitions_per_s']:.2f} of the unsigned mesh); received "
          f"{star_ing['received']}/{star_ing['expected']}, refused {star_ing['bus_refused']}")
    by_actors = {n: learner_side("star-ingest", 2.0, out, n) for n in (1, 2, 4, 8)}
    print("learner ingest on a block's bus by actor count: " + ", ".join(
        f"{n} → {r['transitions_per_s']:.0f}/s (lost {r['lost']})" for n, r in by_actors.items()))
    swaps = [swap_side(h, args.seconds, out) for h in ([256, 256], [896, 896])]
    for s in swaps:
        print(f"checkpoint {s['megabytes']:.2f} MB: publish→swap p50 {s['p50_ms']:.1f} ms, p99 {s['p99_ms']:.1f} ms "
              f"({s['swapped']}/{s['published']} swapped)")
    if args.json:
        Path(args.json).write_text(json.dumps({"latency": lat, "rounds": per_round, "ingest": ing,
                                               "signed_ingest": signed_ing, "star_ingest": star_ing,
                                               "star_ingest_by_actors": by_actors, "swap": swaps},
                                              indent=2))


if __name__ == "__main__":
    main()
