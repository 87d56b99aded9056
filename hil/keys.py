"""Every zenoh key expression of a block, in one place.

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
    hil/<block>/roster                launcher → all      each sender's incarnation and counter floor

`Keys.senders(key, payload)` says which principals (`hil.signing`) may send a message on a
key: the authority a signed bus enforces on every receiver.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from fnmatch import fnmatchcase

__all__ = ["Keys", "PUBLISHERS", "READERS"]

# Who may publish on each key under hil/<block>/ ("{a}": an actor id), in match order (the
# named health keys before the actors'). The one table behind the signature check
# (`Keys.senders`) and the router's ACL (`Keys.published_by`).
PUBLISHERS = {
    "acks": ("learner",), "checkpoints": ("learner",), "keeper": ("keeper",), "halt": ("keeper", "launcher"),
    "roster": ("launcher",),
    "freeze": ("actor:*",),
    "transitions/{a}": ("actor:{a}",), "state/{a}": ("actor:{a}",), "events/{a}": ("actor:{a}",),
    "operator/{a}": ("operator:{a}", "safety:{a}"),  # an E-stop clear: safety:{a} only
    "health/learner": ("learner",), "health/keeper": ("keeper",),
    "health/op-{a}": ("operator:{a}", "safety:{a}"), "health/{a}": ("actor:{a}",),
}


# Who may receive each key (the router's ACL on what it forwards, `Keys.read_by`): what each
# process subscribes to, and no more. An actor host reads its own operator key, the
# checkpoints, acks, the keeper's word, halts and the roster; nothing of another actor.
_EVERYONE = ("learner", "keeper", "actor:*", "operator:*", "safety:*")
READERS = {
    "acks": ("actor:*",), "checkpoints": ("actor:*",), "keeper": ("actor:*", "operator:*", "safety:*"),
    "halt": (*_EVERYONE, "launcher"), "roster": _EVERYONE, "freeze": ("learner",),
    "transitions/{a}": ("learner",), "events/{a}": ("keeper",), "health/{a}": ("launcher",),
    "operator/{a}": ("actor:{a}",), "state/{a}": ("operator:{a}", "safety:{a}"),
}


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

    @property
    def roster(self) -> str:
        return self._k("roster")

    def health(self, proc: str) -> str:
        return self._k("health", proc)

    @property
    def all_health(self) -> str:
        return f"hil/{self.block}/health/*"

    def senders(self, key: str, payload: bytes = b"") -> tuple[str, ...]:
        """Principal patterns allowed to send `payload` on `key` (() = nobody), from `PUBLISHERS`."""
        prefix = f"hil/{self.block}/"
        if not key.startswith(prefix):
            return ()
        rest = key[len(prefix):]
        for chunk, who in PUBLISHERS.items():
            m = re.fullmatch(re.escape(chunk).replace(re.escape("{a}"), "([^/*$?#]+)"), rest)
            if m is None:
                continue
            actor = m.group(1) if m.groups() else ""
            if chunk == "operator/{a}" and _is_estop_clear(payload):
                return (f"safety:{actor}",)  # only the safety operator's credential clears an E-stop
            return tuple(w.format(a=actor) for w in who)
        return ()

    def published_by(self, principal: str) -> list[str]:
        """Every key `principal` may publish on (the router's ACL, `hil.zenoh_auth`)."""
        ident = principal.partition(":")[2]
        out = []
        for chunk, who in PUBLISHERS.items():
            if "{a}" in chunk and not ident:
                continue
            if any(fnmatchcase(principal, w.format(a=ident)) for w in who):
                out.append(self._k(*chunk.format(a=ident).split("/")))
        return out


    def read_by(self, principal: str) -> list[str]:
        """Every key expression `principal` may receive (the router's ACL, `hil.zenoh_auth`)."""
        ident = principal.partition(":")[2]
        out = []
        for chunk, who in READERS.items():
            for w in who:
                if "{a}" in w:
                    if ident and fnmatchcase(principal, w.format(a=ident)):
                        out.append(self._k(*chunk.format(a=ident).split("/")))
                elif fnmatchcase(principal, w):
                    out.append(f"hil/{self.block}/{chunk.replace('{a}', '*')}")
        return sorted(set(out))


def _is_estop_clear(payload: bytes) -> bool:
    """Only the safety operator's credential clears an E-stop (undecodable: the actor refuses it anyway)."""
    from hil.codec import CodecError
    from hil.messages import OperatorMessage

    try:
        return OperatorMessage.from_bytes(payload).kind == "estop_clear"
    except (CodecError, ValueError, TypeError):
        return False
