"""Teleop with pygame (keyboard, and a joystick/gamepad when one is connected), and the
headless stub: the same code path driven by a JSON-lines script of timed events posted
as real pygame events (under SDL's dummy video driver when there is no display).

Keys (one person may hold every role; each message carries the role it is sent in):

    T  takeover (intervention actor)        H  handback (intervention actor)
    arrows  move x / y    PgUp / PgDn  move z    Q / E  yaw     (while holding authority)
    Y  label success (reward labeler)       N  label failure (reward labeler)
    SPACE  E-stop (anyone)                  C  clear E-stop (the safety operator only)
    ESC / window close: quit

A stock env's Box action of n dims: its first four dims on the arrows, PgUp/PgDn and Q/E,
then 1/2, 3/4, 5/6, 7/8, 9/0, U/I, J/K, M/, (minus/plus); the window shows the map.

Joystick (when connected): left stick x / y, right stick vertical z, buttons
0 takeover, 1 handback, 2 E-stop, 3 clear E-stop.

Stub script lines (JSON): {"step": 12, "key": "t"} fires when the actor's state reaches
step 12 (of "episode", default 1); {"t": 1.5, "key": "t"} fires 1.5 s after start.
"action": "press" (default) | "down" | "up". {"step": 20, "screenshot": "name.png"} saves the
window as drawn for that state into the operator's --out folder. Tampering, for tests of the actor's checks:
"stamp_shift_s": -1.0 stamps the message it produces 1 s older; "seq_shift": -2 gives
it a sequence number 2 below the last one (out of order).
"""

from __future__ import annotations

import json
import os
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from hil.config import OperatorConfig
from hil.messages import ActorState, OperatorMessage, first_seq

__all__ = ["KEY_HELP", "StubScript", "StubEvent", "TeleopCore", "load_stub_script", "key_map", "key_map_lines"]

KEY_HELP = __doc__.split("Keys", 1)[1].split("Stub script", 1)[0]

_COMMANDS = {"t": ("takeover", "intervention_actor"), "h": ("handback", "intervention_actor"),
             "y": ("label", "reward_labeler"), "n": ("label", "reward_labeler"),
             "space": ("estop", "safety_operator"), "c": ("estop_clear", "safety_operator")}
# A stock env's Box action of n dims: the cell's four pairs for its first four, then these
# (minus, plus) pairs: up to 4 + 8 = 12 dims from the keyboard.
_EXTRA_PAIRS = (("1", "2"), ("3", "4"), ("5", "6"), ("7", "8"), ("9", "0"), ("u", "i"), ("j", "k"), ("m", ","))
_CELL_PAIRS = (("left", "right"), ("down", "up"), ("page down", "page up"), ("e", "q"))


def key_map(act_dim: int) -> tuple[tuple[int, str, str], ...]:
    """((action index, minus key, plus key), ...) for an action of `act_dim` dims, generated from
    the space: the cell's arrows, PgUp/PgDn and Q/E first, then digit and letter pairs."""
    pairs = (_CELL_PAIRS + _EXTRA_PAIRS)[:act_dim]
    if act_dim > len(pairs):
        raise ValueError(f"keyboard teleop drives at most {len(pairs)} action dims, the env has {act_dim}")
    return tuple((i, minus, plus) for i, (minus, plus) in enumerate(pairs))


def key_map_lines(act_dim: int) -> list[str]:
    """The key map in words for the window: the cell's axes by name, a stock env's as a0, a1, …"""
    if act_dim == 4:
        return ["arrows x/y   PgUp/PgDn z   Q/E yaw"]
    short = {"left": "Left", "right": "Right", "down": "Down", "up": "Up", "page down": "PgDn", "page up": "PgUp"}
    items = [f"a{i} {short.get(m, m.upper())}/{short.get(p, p.upper())}" for i, m, p in key_map(act_dim)]
    return ["   ".join(items[k:k + 3]) for k in range(0, len(items), 3)]
_BUTTONS = {0: "t", 1: "h", 2: "space", 3: "c"}


@dataclass(frozen=True)
class StubEvent:
    key: str = ""
    action: str = "press"  # "press" | "down" | "up"
    screenshot: str = ""  # instead of a key: save the window (a PNG file name) when due
    step: int | None = None
    episode: int = 1
    t: float | None = None
    stamp_shift_s: float = 0.0
    seq_shift: int = 0


def load_stub_script(path: str | Path) -> list[StubEvent]:
    events = []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            raw = json.loads(line)
            ev = StubEvent(**raw)
        except (json.JSONDecodeError, TypeError) as exc:
            raise ValueError(f"{path}:{n}: not a stub event ({exc}): {line}") from exc
        if (ev.step is None) == (ev.t is None):
            raise ValueError(f"{path}:{n}: give exactly one of 'step' or 't'")
        if bool(ev.key) == bool(ev.screenshot):
            raise ValueError(f"{path}:{n}: give exactly one of 'key' or 'screenshot'")
        if ev.screenshot and (Path(ev.screenshot).name != ev.screenshot or not ev.screenshot.endswith(".png")):
            raise ValueError(f"{path}:{n}: a screenshot is a plain file name ending in .png, got {ev.screenshot!r}")
        if ev.action not in ("press", "down", "up"):
            raise ValueError(f"{path}:{n}: action must be press, down or up")
        events.append(ev)
    return events


class StubScript:
    """Posts the script's events as real pygame KEYDOWN/KEYUP events when they are due."""

    def __init__(self, events: list[StubEvent], start: float) -> None:
        self.pending = list(events)
        self.start = start
        self._release: list = []
        self.screenshots: list[str] = []  # due, not yet saved (the operator saves after drawing)

    def post_due(self, state: ActorState | None, now: float) -> None:
        import pygame

        for code in self._release:  # a "press" releases on the next tick
            pygame.event.post(pygame.event.Event(pygame.KEYUP, key=code, mod=0))
        self._release = []
        keep = []
        for ev in self.pending:
            due = (ev.t is not None and now - self.start >= ev.t) or (
                ev.step is not None and state is not None and
                (state.episode, state.step) >= (ev.episode, ev.step))
            if not due:
                keep.append(ev)
                continue
            if ev.screenshot:
                self.screenshots.append(ev.screenshot)
                continue
            code = pygame.key.key_code(ev.key)
            extra = {"hil_stamp_shift": ev.stamp_shift_s, "hil_seq_shift": ev.seq_shift}
            if ev.action in ("press", "down"):
                pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=code, mod=0, **extra))
            if ev.action == "up":
                pygame.event.post(pygame.event.Event(pygame.KEYUP, key=code, mod=0))
            if ev.action == "press":
                self._release.append(code)
        self.pending = keep


class TeleopCore:
    """pygame events → operator messages for one actor. `tick(state)` once per control tick."""

    def __init__(self, sender: str, cfg: OperatorConfig, clock: Callable[[], float] = time.time) -> None:
        import pygame

        self.pg, self.sender, self.cfg, self.clock = pygame, sender, cfg, clock
        os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
        pygame.display.init()
        pygame.joystick.init()
        self.joystick = pygame.joystick.Joystick(0) if pygame.joystick.get_count() else None
        self.joystick_note = (f"joystick: {self.joystick.get_name()}" if self.joystick else
                              "no joystick connected: keyboard only")
        self.seq = first_seq()  # a restarted operator numbers on after its predecessor
        self.held: set[str] = set()
        self.holding = False
        self.quit = False
        self.sent: list[OperatorMessage] = []
        self.key_events: list[tuple[float, str]] = []  # (wall time of the pygame event, key) for latency
        self.view_px = 0  # camera size asked of the actor in every message (the window sets it)
        self.refusals: deque[str] = deque(maxlen=3)  # keys refused here, before the bus, in words
        self.act_dim = 4  # until the first state says otherwise
        self.counts: Counter[str] = Counter()

    def _msg(self, kind: str, role: str, reply_to: int, action=None, label: str = "",
             stamp_shift: float = 0.0, seq_shift: int = 0) -> OperatorMessage:
        self.seq += 1
        msg = OperatorMessage(self.sender, self.seq + seq_shift, self.clock() + stamp_shift, role, kind, reply_to,
                              action, label, self.view_px)
        self.sent.append(msg)
        return msg

    def tick(self, state: ActorState | None) -> list[OperatorMessage]:
        """Read this tick's pygame events; the messages to publish (lockstep: always ≥ 1)."""
        pg = self.pg
        reply_to = state.step if state is not None else -1
        if state is not None:
            self.act_dim = len(state.base_action)  # the actor's action interface: the cell's 4 or the env's n
        if state is not None and state.authority != "operator" and self.holding and state.step > 0:
            self.holding = False  # the actor ended the takeover (E-stop, episode end)
        out: list[OperatorMessage] = []
        for ev in pg.event.get():
            if ev.type == pg.QUIT:
                self.quit = True
            elif ev.type in (pg.KEYDOWN, pg.KEYUP):
                name = pg.key.name(ev.key)
                if ev.type == pg.KEYUP:
                    self.held.discard(name)
                    continue
                if name == "escape":
                    self.quit = True
                    continue
                self.key_events.append((self.clock(), name))
                self.held.add(name)
                out.extend(self._command(name, reply_to, getattr(ev, "hil_stamp_shift", 0.0),
                                         getattr(ev, "hil_seq_shift", 0)))
            elif ev.type == pg.JOYBUTTONDOWN and ev.button in _BUTTONS:
                self.key_events.append((self.clock(), _BUTTONS[ev.button]))
                out.extend(self._command(_BUTTONS[ev.button], reply_to))
        if self.holding and not any(m.kind == "handback" for m in out):
            action = self._action()
            # No key held, no stick moved: "hold", so the actor holds the cell still (a hold
            # step: out of replay and of the quota) instead of recording zero motion as a lesson.
            out.append(self._msg("action", "intervention_actor", reply_to, action) if any(action) else
                       self._msg("hold", "intervention_actor", reply_to))
        if not out and state is not None:  # lockstep: every state gets a reply
            out.append(self._msg("watch", "supervisor", reply_to))
        return out

    def _command(self, name: str, reply_to: int, stamp_shift: float = 0.0, seq_shift: int = 0) -> list[OperatorMessage]:
        if name not in _COMMANDS:
            return []
        kind, role = _COMMANDS[name]
        if kind == "estop_clear" and not self.cfg.safety_credential:  # the bus would refuse it: say why here
            owner = self.cfg.safety_owner or "the card's safety owner"
            self.refusals.append(f"C refused: only the safety operator ({owner}) clears an E-stop; this window "
                                 f"is {self.cfg.person or 'unnamed'} (operator.person)")
            self.counts["refused_estop_clear"] += 1
            return []
        if kind == "takeover":
            self.holding = True
        elif kind == "handback":
            self.holding = False
        label = {"y": "success", "n": "failure"}.get(name, "")
        return [self._msg(kind, role, reply_to, label=label, stamp_shift=stamp_shift, seq_shift=seq_shift)]

    def _action(self) -> tuple[float, ...]:
        a = [0.0] * self.act_dim
        moves = {m: (i, -1.0) for i, m, _ in key_map(self.act_dim)} | {p: (i, 1.0) for i, _, p in key_map(self.act_dim)}
        for name in self.held:
            if name in moves:
                i, sign = moves[name]
                a[i] += sign * self.cfg.teleop_speed
        if self.joystick is not None:  # left stick x / y, right stick vertical z; screen y points down
            for axis, i, sign in ((0, 0, 1.0), (1, 1, -1.0), (3, 2, -1.0)):
                if i >= self.act_dim:
                    continue
                v = self.joystick.get_axis(axis) if axis < self.joystick.get_numaxes() else 0.0
                a[i] += sign * self.cfg.teleop_speed * v if abs(v) > 0.1 else 0.0
        return tuple(max(-1.0, min(1.0, v)) for v in a)  # type: ignore[return-value]
