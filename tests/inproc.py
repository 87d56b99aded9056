"""Test helper: a whole block in one process over the in-process bus."""


def run_in_process_block(cfg, tmp_path, actors, drain_timeout_s=30.0):
    """A block in one process over the in-process bus: the learner in a thread, then each
    actor (id, out folder, steps, seed) in turn. Returns (learner counters, actor statuses)."""
    import threading
    import time

    from hil.actors.process import run_actor
    from hil.learner.process import run_learner
    from hil.transport import Bus

    bus = Bus()
    stop = {"v": False}
    result = {}
    learner = threading.Thread(target=lambda: result.setdefault(
        "learner", run_learner(cfg, tmp_path / "learner", bus=bus, stop=lambda: stop["v"])))
    learner.start()
    time.sleep(0.3)
    try:
        statuses = [run_actor(cfg, aid, out, steps, seed=seed, bus=bus, drain_timeout_s=drain_timeout_s)
                    for aid, out, steps, seed in actors]
    finally:
        stop["v"] = True
        learner.join(timeout=120)
    return result["learner"], statuses
