"""Budget keeper over real zenoh (two sessions on loopback, keeper in a thread of this
process): the cost of metering every step, as a ratio of actor steps/s with and without
the keeper in the same run, and the overshoot past the limit over repeated halts.

    python bench/keeper.py [--steps 600] [--halts 10]
"""

from __future__ import annotations

import argparse
import threading
import time
from dataclasses import replace

import hil  # noqa: F401
import numpy as np

from hil.actors.build import make_components
from hil.actors.loop import ActorLoop
from hil.actors.metering import MeterLink
from hil.budgets.card import DEFAULT_CARD, load_card
from hil.budgets.keeper import run_keeper
from hil.config import load_config
from hil.keys import Keys
from hil.inbox import HaltListener
from hil.transport import ZenohTransport, free_ports


def _pair(block: str):
    pa, pk = free_ports(2)
    base = load_config(overrides=["cell.slice=nominal", "actor.mode=nominal", f"transport.block={block}"])
    actor = replace(base.transport, listen=(f"tcp/127.0.0.1:{pa}",), connect=(f"tcp/127.0.0.1:{pk}",))
    keeper = replace(base.transport, listen=(f"tcp/127.0.0.1:{pk}",), connect=(f"tcp/127.0.0.1:{pa}",))
    return base, actor, keeper


def run(steps: int, limit: int | None, block: str) -> tuple[float, dict | None]:
    cfg, actor_tc, keeper_tc = _pair(block)
    card = load_card(DEFAULT_CARD)
    card = replace(card, budget=replace(card.budget, env_steps=limit or 10**9, episodes=10**9))
    ta = ZenohTransport(actor_tc)
    stop = {"v": False}
    result = {}
    keeper = None
    if limit is not None:
        tk = ZenohTransport(keeper_tc)
        keeper = threading.Thread(target=lambda: result.setdefault("s", run_keeper(
            cfg, card, None, transport=tk, stop=lambda: stop["v"])))
        keeper.start()
        time.sleep(1.0)
    env, safety, base, slot = make_components(cfg)
    keys = Keys(block)
    loop = ActorLoop("a0", env, cfg.actor, safety, base, slot, seed=0, halt=HaltListener(ta, keys, slot.rejections).halted)
    if limit is not None:
        loop.attach([MeterLink("a0", ta, keys, 0.1, False, halted=loop.halt_requested)])
    t0 = time.perf_counter()
    episode = 0
    while loop.stats.steps < steps and not loop.halted:
        episode += 1
        loop.run_episode(episode, episode, max_steps=steps)
    rate = loop.stats.steps / (time.perf_counter() - t0)
    time.sleep(1.5 if limit is not None else 0)
    stop["v"] = True
    if keeper is not None:
        keeper.join(timeout=10)
        tk.close()
    ta.close()
    return rate, result.get("s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--halts", type=int, default=10)
    args = ap.parse_args()
    plain, _ = run(args.steps, None, "kb0")
    metered, _ = run(args.steps, 10**9, "kb1")
    print(f"actor steps/s (nominal skill, free-running): without keeper {plain:.0f}, metered {metered:.0f} "
          f"→ ratio {metered / plain:.2f}")
    over = []
    for i in range(args.halts):
        limit = int(np.random.default_rng(i).integers(50, 300))
        _, status = run(limit + 200, limit, f"kh{i}")
        over.append(status["overshoot_steps"].get("a0", -1))
    print(f"overshoot past the limit over {args.halts} halts: {over} (goal ≤ 1 step)")


if __name__ == "__main__":
    main()
