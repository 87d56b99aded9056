"""What the launcher says about training while it runs: how long is left, and who sets the pace.

`TrainingProgress.update(now, steps, updates, flow_wait_s)` is fed the block's counters
every couple of seconds (env steps sent by all actors, the learner's critic updates, the
actors' summed wait for the learner, s) and returns what to add to the progress line and
the notes to print after it:

- once training has run `warm_s` (30 s): the time left, from the step rate over the last
  `window_s`, and the stages after training, estimated from the baseline's own evaluation
  (`after_training_s`); kept current at every call;
- when the actors spent more than `pace_fraction` of the last window waiting for the
  learner's updates: the learner cannot keep the card's UTD at the actors' speed, so the
  block runs at the learner's (said every `note_every_s`, 2 min, while it lasts).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

__all__ = ["TrainingProgress", "AFTER_TRAINING_PER_BASELINE_EVAL"]

# The stages after training (selection, evaluation, Stage B, Stage C, what is left of the arms,
# the report) took 8× the baseline's 200-episode evaluation in the default block (72 s against
# 9 s, both split over two processes, the arms beside training; AMD EPYC family 25 model 1,
# AVX2, 2 cores): the estimate scales with the host through that evaluation.
AFTER_TRAINING_PER_BASELINE_EVAL = 8.0


@dataclass
class TrainingProgress:
    total_steps: int
    utd: int
    after_training_s: float = 0.0  # estimated stages after training (s); 0 = not said
    warm_s: float = 30.0
    window_s: float = 30.0
    pace_fraction: float = 0.25
    note_every_s: float = 120.0
    t0: float = 0.0
    _samples: deque = field(default_factory=deque)  # (now, steps, updates, flow_wait_s)
    _last_pace_note: float = -1e9

    def update(self, now: float, steps: int, updates: int, flow_wait_s: float) -> tuple[str, list[str]]:
        """(what to add to this progress line, lines to print after it)."""
        self._samples.append((now, steps, updates, flow_wait_s))
        while len(self._samples) > 2 and now - self._samples[1][0] >= self.window_s:
            self._samples.popleft()
        eta = self.eta_s(now)
        suffix = ""
        if eta is not None:
            after = f" + ~{self.after_training_s / 60:.1f} min after" if self.after_training_s > 0 else ""
            suffix = f"  ~{eta / 60:.1f} min of training left{after}"
        pace = self.pace_note(now)
        return suffix, [pace] if pace else []

    def eta_s(self, now: float) -> float | None:
        """Seconds of training left at the recent step rate; None before `warm_s` or without a rate."""
        if now - self.t0 < self.warm_s or len(self._samples) < 2:
            return None
        (t_a, s_a, _, _), (t_b, s_b, _, _) = self._samples[0], self._samples[-1]
        if t_b <= t_a or s_b <= s_a:
            return None
        return max(0.0, self.total_steps - s_b) / ((s_b - s_a) / (t_b - t_a))

    def pace_note(self, now: float) -> str:
        if len(self._samples) < 2 or now - self._last_pace_note < self.note_every_s:
            return ""
        (t_a, _, u_a, w_a), (t_b, _, u_b, w_b) = self._samples[0], self._samples[-1]
        span = t_b - t_a
        if span < self.window_s / 2 or (w_b - w_a) / span <= self.pace_fraction:
            return ""
        self._last_pace_note = now
        return (f"  the learner sets the pace: the actors waited {(w_b - w_a) / span:.0%} of the last {span:.0f} s "
                f"for its updates ({(u_b - u_a) / span:.0f} critic updates/s at UTD {self.utd}): training takes as "
                "long as the learner needs to keep the card's update-to-data ratio")
