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

`Keys.senders(key, payload)` says which principals (`hil.signing`) may send a message on a
key: the authority a signed bus enforces on every receiver.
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

    def senders(self, key: str, payload: bytes = b"") -> tuple[str, ...]:
        """Principal patterns allowed to send `payload` on `key` (() = nobody)."""
        parts = key.split("/")
        if len(parts) < 3 or parts[0] != "hil" or parts[1] != self.block:
            return ()
        kind, rest = parts[2], parts[3] if len(parts) == 4 else ""
        fixed = {"acks": ("learner",), "checkpoints": ("learner",), "keeper": ("keeper",),
                 "halt": ("keeper", "launcher"), "freeze": ("actor:*",)}
        if kind in fixed and not rest:
            return fixed[kind]
        if not rest:
            return ()
        if kind in ("transitions", "state", "events"):
            return (f"actor:{rest}",)
        if kind == "operator":
            return (f"safety:{rest}",) if _is_estop_clear(payload) else (f"operator:{rest}", f"safety:{rest}")
        if kind == "health":
            if rest in ("learner", "keeper"):
                return (rest,)
            if rest.startswith("op-"):
                return (f"operator:{rest[3:]}", f"safety:{rest[3:]}")
            return (f"actor:{rest}",)
        return ()


def _is_estop_clear(payload: bytes) -> bool:
    """Only the safety operator's credential clears an E-stop (undecodable: the actor refuses it anyway)."""
    from hil.codec import CodecError
    from hil.messages import OperatorMessage

    try:
        return OperatorMessage.from_bytes(payload).kind == "estop_clear"
    except (CodecError, ValueError, TypeError):
        return False
