"""Every zenoh key expression of a block, in one place (DESIGN §3).

    hil/<block>/transitions/<actor>   actor → learner     batches of transitions, seq-numbered
    hil/<block>/acks                  learner → actors    highest persisted seq per actor
    hil/<block>/checkpoints           learner → actors    policy weights + version
    hil/<block>/operator/<actor>      operator → actor    takeover, action, handback, label, E-stop
    hil/<block>/state/<actor>         actor → operator    what a supervisor sees
    hil/<block>/events/<proc>         all → keeper        authority, reset, safety, budget charges
    hil/<block>/freeze                actors → learner    training freeze / release (reward ambiguity)
    hil/<block>/keeper                keeper → actors     metered ticks per actor + the budget left
    hil/<block>/halt                  keeper → all        halt with reason
    hil/<block>/health/<proc>         all → launcher      heartbeat with progress counters
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Keys"]


@dataclass(frozen=True)
class Keys:
    block: str

    def _k(self, *parts: str) -> str:
        for p in parts:
            if not p or any(c in p for c in "/*$?#"):
                raise ValueError(f"invalid key chunk {p!r}")
        return "/".join(("hil", self.block, *parts))

    def transitions(self, actor: str) -> str:
        return self._k("transitions", actor)

    @property
    def all_transitions(self) -> str:
        return f"hil/{self.block}/transitions/*"

    @property
    def acks(self) -> str:
        return self._k("acks")

    @property
    def checkpoints(self) -> str:
        return self._k("checkpoints")

    def operator(self, actor: str) -> str:
        return self._k("operator", actor)

    def state(self, actor: str) -> str:
        return self._k("state", actor)

    def events(self, proc: str) -> str:
        return self._k("events", proc)

    @property
    def keeper(self) -> str:
        return self._k("keeper")

    @property
    def all_events(self) -> str:
        return f"hil/{self.block}/events/*"

    @property
    def freeze(self) -> str:
        return self._k("freeze")

    @property
    def halt(self) -> str:
        return self._k("halt")

    def health(self, proc: str) -> str:
        return self._k("health", proc)

    @property
    def all_health(self) -> str:
        return f"hil/{self.block}/health/*"
