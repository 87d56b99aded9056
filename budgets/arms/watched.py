"""The supervised evaluation: the seeded person model watches an arm's episodes, as at a real
cell, and takes over when it would; its takeovers per episode are the arm's interventions,
the ΔI term the seed's hypothesis is about. The unassisted evaluation stays the primary
success figure; this one runs beside it on the first evaluation seeds.

`WatchingPerson` is an actor hook: before each step it shows the person what a person at
the cell sees (the policy's state, the true fixture frame, the base action) and, while the
person holds authority, sends the person's command in place of the policy's. The person
commands the cell directly (α shown as −1, whatever the arm's actor mode): a takeover at a
real cell is not a residual label, and the same episodes must draw the same takeovers
whichever route produced them (residual-zero's equal the baseline's). The steps
it commanded are recorded as intervened, so the report counts takeovers from the MCAP files
(`takeovers_per_episode`), and `hil report` regenerates them.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from hil.actors.hooks import ActorHook, StepStart
from hil.cell.layout import wrist_force_n
from hil.config import HilConfig
from hil.messages import ActorState
from hil.operator.person import PersonSupervisor
from hil.records import STEP_TOPIC
from hil.seeds import seed_range
from hil.stats import wilson_interval

__all__ = ["WatchingPerson", "SUPERVISED_DIR", "watched_evaluation", "takeovers_per_episode"]

SUPERVISED_DIR = "eval-supervised"  # DIR/eval-supervised/<arm>/*.mcap


class WatchingPerson(ActorHook):
    RANK = {"before": 30}  # where the operator link sits: after faults, before the policy acts

    def __init__(self, actor_id: str, cell, cfg: HilConfig, seed: int = 0) -> None:
        period = 1.0 / cfg.cell.control_hz
        self.id, self.cell = actor_id, cell
        self.person = PersonSupervisor("person", cfg.operator.supervisor, cfg.cell.action, period, seed,
                                       clock=lambda: 0.0)
        self.holding, self.takeovers = False, 0
        self._commanded = False  # the last step went out under the person's authority

    def before(self, step: StepStart) -> StepStart:
        seen = ActorState(self.id, step.episode, step.t, step.base.phase, "operator" if self.holding else "policy",
                          False, wrist_force_n(step.state), 0.0, step.state, self.cell.true_state(), {},
                          tuple(float(v) for v in step.base.action), -1.0)
        command = None
        for msg in self.person.on_state(seen):
            if msg.kind == "takeover":
                self.holding = True
            elif msg.kind == "handback":
                self.holding = False
            elif msg.kind == "action" and msg.action is not None:
                command = np.asarray(msg.action, np.float32)
        commanded = self.holding and command is not None
        # A takeover is an onset of the person's authority over the steps sent, as the report
        # counts them from the MCAP files: a hand-back and a takeover in one step, or a takeover
        # before any command, change nothing that was sent.
        self.takeovers += commanded and (step.t == 0 or not self._commanded)
        self._commanded = commanded
        if commanded:
            return replace(step, authority="operator", operator_action=command)
        return step


def watched_evaluation(cfg: HilConfig, run_cfg: HilConfig, policy: str, slice_name: str, episodes: int,
                       out_dir: Path, hooks=None, seed: int = 0) -> int:
    """`episodes` of an arm on the first evaluation seeds with the person watching; returns its takeovers."""
    from hil.actors.evaluate import run_episodes
    from hil.cell.protocol import cell_of

    people: list[WatchingPerson] = []

    def with_person(env, loop):
        people.append(WatchingPerson(loop.id, cell_of(env), run_cfg, seed))
        return [*(hooks(env, loop) if hooks is not None else []), people[-1]]

    run_episodes(run_cfg, policy, slice_name, episodes, seed_range("evaluation").start, Path(out_dir), with_person,
                 name="watched")
    return people[0].takeovers if people else 0


def takeovers_per_episode(files: list[Path], episode_topics) -> dict | None:
    """Takeovers (onsets of operator authority) per episode over a supervised evaluation, with a
    95 % interval (normal on the per-episode counts), and the success rate under supervision."""
    from hil.records import EPISODE_TOPIC

    counts, successes = [], 0
    for f in files:
        topics = episode_topics(f)
        ep = (topics.get(EPISODE_TOPIC) or [None])[-1]
        if ep is None:
            continue
        flags = [s["authority"] == "operator" for s in topics.get(STEP_TOPIC, [])]
        counts.append(sum(1 for i, on in enumerate(flags) if on and (i == 0 or not flags[i - 1])))
        successes += bool(ep["success"])
    if not counts:
        return None
    x = np.asarray(counts, float)
    half = 1.96 * x.std(ddof=1) / np.sqrt(len(x)) if len(x) > 1 else float("inf")
    lo, hi = wilson_interval(successes, len(x))
    return {"episodes": len(x), "takeovers_per_episode": float(x.mean()),
            "ci95": [max(0.0, float(x.mean() - half)), float(x.mean() + half)],
            "success_supervised": successes / len(x),
            "success_supervised_ci95": [lo, hi]}
