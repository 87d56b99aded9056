"""Test helper: a whole block in one process over the in-process bus."""


def run_in_process_block(cfg, tmp_path, actors, drain_timeout_s=30.0, card=None, operator_viz=None):
    """A block in one process over the in-process bus: the learner in a thread, then each
    actor (id, out folder, steps, seed) in turn, with its operator in a thread when
    cfg.operator.mode names one, and the budget keeper in a thread when a card is given.
    Returns (learner counters, actor statuses); operator statuses are in
    `run_in_process_block.operators` (one per actor), the keeper's in `.keeper`."""
    import threading
    import time

    from hil.actors.process import run_actor
    from hil.learner.process import run_learner
    from hil.operator.process import run_operator
    from hil.transport import Bus

    import queue

    bus = Bus()
    stop = {"v": False}
    result = {}
    beats: queue.Queue = queue.Queue()
    bus.transport().subscribe("hil/block/health/learner", beats)
    learner = threading.Thread(target=lambda: result.setdefault(
        "learner", run_learner(cfg, tmp_path / "learner", bus=bus, stop=lambda: stop["v"])))
    learner.start()
    beats.get(timeout=60)  # the learner is subscribed (as the launcher waits for its heartbeat)
    keeper = None
    run_in_process_block.keeper = None
    if card is not None:
        from dataclasses import replace

        from hil.budgets.keeper import run_keeper

        cfg = replace(cfg, block=replace(cfg.block, keeper=True))
        keeper_result = {}
        keeper = threading.Thread(target=lambda: keeper_result.setdefault("s", run_keeper(
            cfg, card, tmp_path / "keeper", bus=bus, stop=lambda: stop["v"])))
        keeper.start()
        time.sleep(0.3)
    run_in_process_block.operators = []
    try:
        statuses = []
        for aid, out, steps, seed in actors:
            op_thread, op_stop, op_result = None, {"v": False}, {}
            if cfg.operator.mode != "none":
                op_thread = threading.Thread(target=lambda a=aid: op_result.setdefault("s", run_operator(
                    cfg, a, cfg.operator.mode, tmp_path / "operators" / a, bus=bus, stop=lambda: op_stop["v"],
                    viz=operator_viz)))
                op_thread.start()
                time.sleep(0.2)
            try:
                statuses.append(run_actor(cfg, aid, out, steps, seed=seed, bus=bus, drain_timeout_s=drain_timeout_s))
            finally:
                op_stop["v"] = True
                if op_thread is not None:
                    op_thread.join(timeout=30)
                    run_in_process_block.operators.append(op_result.get("s"))
    finally:
        stop["v"] = True
        learner.join(timeout=120)
        if keeper is not None:
            keeper.join(timeout=30)
            run_in_process_block.keeper = keeper_result.get("s")
    return result["learner"], statuses
