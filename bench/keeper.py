"""Budget keeper over real zenoh (two sessions on loopback, the keeper in its own process as
in a block): the cost of metering, as a ratio of a free-running actor's steps/s with and
without the keeper in the same run — metered step by step (`block.lease_max_steps = 1`,
the rule before leases) and by lease (the default, 64) — and the overshoot past the limit
over repeated halts with leases on.

    python bench/keeper.py [--steps 3000] [--halts 20] [--lease 64]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time
from dataclasses import replace

import hil  # noqa: F401
import numpy as np

from hil.actors.build import make_components
from hil.actors.loop import ActorLoop
from hil.actors.metering import MeterLink, charge_batch_steps
from hil.budgets.card import DEFAULT_CARD, load_card
from hil.budgets.keeper import run_keeper
from hil.config import load_config
from hil.keys import Keys
from hil.inbox import HaltListener
from hil.transport import ZenohTransport, free_ports


def _pair(block: str, lease: int):
    pa, pk = free_ports(2)
    base = load_config(overrides=["cell.slice=nominal", "actor.mode=nominal", f"transport.block={block}",
                                  "block.actors=1", f"block.lease_max_steps={lease}"])
    actor = replace(base.transport, listen=(f"tcp/127.0.0.1:{pa}",), connect=(f"tcp/127.0.0.1:{pk}",))
    keeper = replace(base.transport, listen=(f"tcp/127.0.0.1:{pk}",), connect=(f"tcp/127.0.0.1:{pa}",))
    return base, actor, keeper


def run(steps: int, limit: int | None, block: str, lease: int = 1) -> tuple[float, dict | None, dict]:
    cfg, actor_tc, keeper_tc = _pair(block, lease)
    card = load_card(DEFAULT_CARD)
    card = replace(card, budget=replace(card.budget, env_steps=limit or 10**9, episodes=10**9))
    ta = ZenohTransport(actor_tc)
    ctx = mp.get_context("spawn")
    stop, results = ctx.Event(), ctx.Queue()
    keeper = None
    if limit is not None:
        keeper = ctx.Process(target=_keeper_process, args=(cfg, card, keeper_tc, stop, results), daemon=True)
        keeper.start()
        time.sleep(3.0)  # the child imports, opens its session and subscribes
    env, safety, base, slot = make_components(cfg)
    keys = Keys(block)
    loop = ActorLoop("a0", env, cfg.actor, safety, base, slot, seed=0, halt=HaltListener(ta, keys, slot.rejections).halted)
    meter = MeterLink("a0", ta, keys, 0.1, False, halted=loop.halt_requested, batch_steps=charge_batch_steps(lease))
    if limit is not None:
        loop.attach([meter])
    t0 = time.perf_counter()
    episode = 0
    while loop.stats.steps < steps and not loop.halted:
        episode += 1
        loop.run_episode(episode, episode, max_steps=steps)
    rate = loop.stats.steps / (time.perf_counter() - t0)
    time.sleep(1.5 if limit is not None else 0)
    stop.set()
    status = None
    if keeper is not None:
        status = results.get(timeout=30)
        keeper.join(timeout=10)
    ta.close()
    return rate, status, meter.counters()


def _keeper_process(cfg, card, keeper_tc, stop, results) -> None:
    transport = ZenohTransport(keeper_tc)
    try:
        results.put(run_keeper(cfg, card, None, transport=transport, stop=stop.is_set))
    finally:
        transport.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--halts", type=int, default=20)
    ap.add_argument("--lease", type=int, default=64, help="block.lease_max_steps of the leased runs")
    ap.add_argument("--rounds", type=int, default=2, help="alternating rounds; the best of each is kept")
    args = ap.parse_args()
    best = {"free": 0.0, "per_step": 0.0, "lease": 0.0}
    for r in range(args.rounds):  # alternate, keep each one's best: this machine is shared and noisy
        best["free"] = max(best["free"], run(args.steps, None, f"kb0{r}")[0])
        best["per_step"] = max(best["per_step"], run(args.steps, 10**9, f"kb1{r}", 1)[0])
        rate, _, counters = run(args.steps, 10**9, f"kb2{r}", args.lease)
        best["lease"] = max(best["lease"], rate)
    print(f"actor steps/s (nominal skill, free-running, best of {args.rounds}): without keeper {best['free']:.0f}; "
          f"metered step by step {best['per_step']:.0f} (ratio {best['per_step'] / best['free']:.2f}); "
          f"by lease of {args.lease} {best['lease']:.0f} (ratio {best['lease'] / best['free']:.2f}; "
          f"waited for a grant on {counters['keeper_lease_waits']} of {args.steps} steps)")
    over = []
    for i in range(args.halts):
        limit = int(np.random.default_rng(i).integers(50, 300))
        _, status, _ = run(limit + 200, limit, f"kh{i}", args.lease)
        over.append(status["overshoot_steps"].get("a0", -1))
    if over:
        print(f"overshoot past the limit over {args.halts} halts with leases: {over} (max {max(over)}; goal ≤ 1 step)")


if __name__ == "__main__":
    main()
