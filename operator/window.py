"""The teleop window: what a supervisor needs to decide on a takeover and to steer once holding.

Layout (scaled to `operator.window_size`, default 1000 × 600 px):

    banner       who holds authority, by colour: green policy, blue operator (you), amber hold,
                 red E-stop (and a red frame round the window while it is latched)
    cameras      front and wrist at `operator.view_px`, scaled to fit, with the calibration's
                 hole estimate (yellow cross) and the tool point (cyan ring) where they project
    right column episode, step, phase; who may clear a latched E-stop; the wrist-force trace,
                 scaled to the forces seen, with the protective-stop limit (red line, or its
                 value when it lies off the scale); the policy's proposed motion beside the
                 sent one (arrows in x-y, bars for z and yaw, and their numbers); what was
                 refused or ended lately and why; the budget left; the key map

The actor renders the cameras only while an operator asks for them (`OperatorMessage.view`).
Works offscreen under SDL's dummy driver; `save(path)` writes what is on screen as PNG.
"""

from __future__ import annotations

from collections import deque
from pathlib import Path

import numpy as np

from hil.messages import ActorState
from hil.operator.teleop import key_map_lines

__all__ = ["TeleopWindow", "AUTHORITY_COLORS"]

AUTHORITY_COLORS = {"policy": (40, 130, 50), "operator": (35, 90, 200), "hold": (200, 140, 20),
                    "estop": (200, 30, 30), "waiting": (90, 90, 90)}
_BANNER = {"policy": "POLICY ACTING", "operator": "OPERATOR HOLDS AUTHORITY", "hold": "OPERATOR HOLDS: NO COMMAND",
           "estop": "E-STOP LATCHED", "waiting": "WAITING FOR THE ACTOR"}
_BG, _PANEL, _TEXT, _DIM = (24, 26, 30), (40, 43, 50), (235, 235, 235), (150, 155, 165)
_LIMIT, _TRACE, _PROPOSAL, _SENT = (230, 50, 50), (120, 200, 255), (255, 160, 40), (240, 240, 240)
_ESTIMATE, _TCP = (255, 230, 0), (0, 230, 230)
_KEYS = ("T take over   H hand back", "arrows x/y   PgUp/PgDn z   Q/E yaw", "Y / N label success / failure",
         "SPACE E-stop   C clear E-stop (safety operator)", "ESC quit")
_NOTICE = (255, 190, 90)


class TeleopWindow:
    def __init__(self, actor_id: str, size: tuple[int, int] = (1000, 600), trace_steps: int = 150) -> None:
        import pygame

        self.pg = pygame
        pygame.font.init()
        self.size = (int(size[0]), int(size[1]))
        self.screen = pygame.display.set_mode(self.size)
        pygame.display.set_caption(f"hil teleop — actor {actor_id}")
        unit = max(12, self.size[1] // 32)
        self.font = pygame.font.Font(None, unit + 4)
        self.small = pygame.font.Font(None, unit)
        self.big = pygame.font.Font(None, 2 * unit + 4)
        self.budget_line = "budget: (no keeper yet)"
        self.forces: deque[float] = deque(maxlen=trace_steps)
        self.frames = 0
        self._episode = -1

    # -- drawing --------------------------------------------------------------------------------
    def draw(self, state: ActorState | None, core) -> None:
        pg, screen = self.pg, self.screen
        w, h = self.size
        authority = "waiting" if state is None else ("estop" if state.estop else state.authority)
        if state is not None and state.step >= 0:
            if state.episode != self._episode:
                self.forces.clear()
                self._episode = state.episode
            self.forces.append(state.force_n)
        screen.fill(_BG)
        banner_h = max(40, h // 11)
        color = AUTHORITY_COLORS.get(authority, AUTHORITY_COLORS["waiting"])
        pg.draw.rect(screen, color, (0, 0, w, banner_h))
        title = _BANNER.get(authority, authority.upper())
        if authority == "operator" and core is not None and core.holding:
            title += " (YOU)"
        self._text(title, (12, banner_h // 2), self.big, _TEXT, anchor="midleft")
        if state is not None:
            where = (f"step {state.step}" if state.step >= 0 else
                     "before it starts" + (": the E-stop holds the cell" if state.estop else ""))
            self._text(f"actor {state.actor}   episode {state.episode}   {where}", (w - 12, banner_h // 2),
                       self.font, _TEXT, anchor="midright")
        cams_w = int(w * 0.62)
        side = min((cams_w - 36) // 2, h - banner_h - 70)
        self._cameras(state, (12, banner_h + 12), side)
        right = (cams_w + 8, banner_h + 12, w - cams_w - 20)
        self._right_column(state, core, right, h)
        if authority == "estop":
            pg.draw.rect(screen, AUTHORITY_COLORS["estop"], (0, 0, w, h), 8)
        pg.display.flip()
        self.frames += 1

    def _text(self, text: str, pos: tuple[int, int], font, color, anchor: str = "topleft") -> int:
        surf = font.render(text, True, color)
        rect = surf.get_rect(**{anchor: pos})
        self.screen.blit(surf, rect)
        return rect.bottom

    def _cameras(self, state: ActorState | None, origin: tuple[int, int], side: int) -> None:
        pg, screen = self.pg, self.screen
        x, y = origin
        images = state.images if state is not None else {}
        for name in ("front", "wrist"):
            rect = pg.Rect(x, y, side, side)
            pg.draw.rect(screen, _PANEL, rect)
            img = images.get(name)
            if img is None:
                why = ("no camera view yet" if state is None else "camera not rendered (no view asked)"
                       if state.force_limit_n else "no cell camera (a stock env's frames go to MCAP)")
                self._text(why, rect.center, self.small, _DIM, anchor="center")
            else:
                surf = pg.surfarray.make_surface(np.ascontiguousarray(img.swapaxes(0, 1)))
                screen.blit(pg.transform.smoothscale(surf, (side, side)), rect)
                scale = side / img.shape[0]
                marks = state.marks.get(name, {})
                if "estimate" in marks:
                    u, v = (int(x + marks["estimate"][0] * scale), int(y + marks["estimate"][1] * scale))
                    pg.draw.line(screen, _ESTIMATE, (u - 9, v), (u + 9, v), 2)
                    pg.draw.line(screen, _ESTIMATE, (u, v - 9), (u, v + 9), 2)
                if "tcp" in marks:
                    u, v = (int(x + marks["tcp"][0] * scale), int(y + marks["tcp"][1] * scale))
                    pg.draw.circle(screen, _TCP, (u, v), 7, 2)
            self._text(name, (x + 6, y + side + 6), self.font, _TEXT)
            x += side + 12
        self._text("+ calibration's hole estimate    o tool point", (origin[0] + 6, y + side + 28), self.small, _DIM)

    def _right_column(self, state: ActorState | None, core, box: tuple[int, int, int], h: int) -> None:
        x, y, width = box
        phase = state.phase if state is not None else "-"
        force = state.force_n if state is not None else 0.0
        limit = state.force_limit_n if state is not None and state.force_limit_n > 0 else 0.0
        y = self._text(f"phase: {phase}", (x, y), self.font, _TEXT) + 4
        latched = state is not None and state.estop
        y = self._text(self._estop_line(latched, core), (x, y), self.font,
                       AUTHORITY_COLORS["estop"] if latched else _DIM) + 4
        if state is not None and not limit:  # no protective-stop limit: not the cell, no wrist sensor
            y = self._text("no wrist force sensor (a stock env)", (x, y), self.font, _DIM) + 8
        else:
            y = self._text(f"wrist force {force:5.1f} N" + (f"   stop at {limit:.0f} N" if limit else ""),
                           (x, y), self.font, _LIMIT if limit and force > 0.8 * limit else _TEXT) + 6
            plot_h = max(60, h // 5)
            trace = self.pg.Rect(x, y, width, plot_h)
            self._force_trace(trace, limit)
            y = trace.bottom + 8
        arrows_h = max(70, h // 5)
        self._arrows(state, self.pg.Rect(x, y, width, arrows_h))
        y += arrows_h + 4
        for label, action, color in (("proposal", state.proposal if state else (), _PROPOSAL),
                                     ("sent", state.sent if state else (), _SENT)):
            if action:
                names = ("x", "y", "z", "yaw") if len(action) == 4 else tuple(f"a{i}" for i in range(len(action)))
                text = f"{label:<8} " + "  ".join(f"{n} {v:+.2f}" for n, v in zip(names, action))
                for line in self._wrapped(text, width):
                    y = self._text(line, (x, y), self.small, color) + 1
        y += 4
        for notice in self.notices(state, core)[-3:]:
            for line in self._wrapped(notice, width):
                y = self._text(line, (x, y), self.small, _NOTICE) + 1
        y = self._text(self.budget_line, (x, y + 2), self.font, _TEXT) + 2
        if core is not None:
            y = self._text(core.joystick_note, (x, y), self.small, _DIM) + 6
        act_dim = core.act_dim if core is not None else 4
        for line in (_KEYS[0], *key_map_lines(act_dim), *_KEYS[2:]):
            y = self._text(line, (x, y), self.small, _DIM) + 1

    def _wrapped(self, text: str, width: int) -> list[str]:
        """`text` in lines that fit `width` px in the small font (words kept whole)."""
        lines, line = [], ""
        for word in text.split():
            trial = f"{line} {word}".strip()
            if line and self.small.size(trial)[0] > width:
                lines.append(line)
                line = word
            else:
                line = trial
        return lines + ([line] if line else [])

    @staticmethod
    def notices(state: ActorState | None, core) -> list[str]:
        """What was refused or ended lately, and why: the actor's words, then this window's."""
        return [*(state.notices if state is not None else ()), *(core.refusals if core is not None else ())]

    @staticmethod
    def _estop_line(latched: bool, core) -> str:
        if not latched:
            return "E-stop: clear (SPACE latches)"
        cfg = getattr(core, "cfg", None)
        if cfg is not None and cfg.safety_credential:
            return "E-stop: LATCHED. C clears it (you are the safety operator)"
        return f"E-stop: LATCHED. Only {getattr(cfg, 'safety_owner', '') or 'the safety operator'} clears it"

    def force_scale(self, limit: float) -> float:
        """The trace's full scale (N): the forces seen, with room above; never under 0.5 N, so
        contact at a few tenths of a newton shows, and the limit only when it is in reach."""
        peak = max(self.forces, default=0.0)
        top = max(peak * 1.25, 0.5)
        return limit * 1.1 if limit and limit <= top * 1.5 else top

    def _force_trace(self, rect, limit: float) -> None:
        pg, screen = self.pg, self.screen
        pg.draw.rect(screen, _PANEL, rect)
        top = self.force_scale(limit)
        to_y = lambda f: rect.bottom - 2 - (rect.height - 4) * min(f, top) / top  # noqa: E731
        self._text(f"{top:.2g} N", (rect.right - 4, rect.top + 3), self.small, _DIM, anchor="topright")
        if limit and limit <= top:
            ly = int(to_y(limit))
            pg.draw.line(screen, _LIMIT, (rect.left, ly), (rect.right, ly), 2)
            self._text(f"{limit:.0f} N protective stop", (rect.right - 4, ly - 2), self.small, _LIMIT, anchor="bottomright")
        elif limit:
            self._text(f"protective stop at {limit:.0f} N (off scale, {limit / top:.0f}x)", (rect.right - 4, rect.top + 18),
                       self.small, _LIMIT, anchor="topright")
        if len(self.forces) >= 2:
            n = self.forces.maxlen
            pts = [(rect.left + rect.width * i / (n - 1), to_y(f)) for i, f in enumerate(self.forces)]
            pg.draw.lines(screen, _TRACE, False, pts, 2)
        self._text("wrist force, last steps", (rect.left + 4, rect.top + 3), self.small, _DIM)

    def _arrows(self, state: ActorState | None, rect) -> None:
        """The proposal (orange) and the sent action (white): x-y as arrows from the centre of a
        square (x right, y up, full scale = 1), z and yaw as bars beside it."""
        pg, screen = self.pg, self.screen
        pg.draw.rect(screen, _PANEL, rect)
        if state is not None and state.proposal and len(state.proposal) != 4:  # a stock env's action: one bar pair per dim
            self._bars(state, rect)
            return
        side = rect.height - 8
        square = pg.Rect(rect.left + 4, rect.top + 4, side, side)
        pg.draw.rect(screen, (70, 74, 82), square, 1)
        c = square.center
        if state is None or not state.proposal:
            self._text("proposal / sent: after the first step", (square.right + 8, rect.top + 6), self.small, _DIM)
            return
        for action, color in ((state.proposal, _PROPOSAL), (state.sent, _SENT)):
            if not action:
                continue
            end = (c[0] + action[0] * side / 2, c[1] - action[1] * side / 2)
            pg.draw.line(screen, color, c, end, 3)
            pg.draw.circle(screen, color, (int(end[0]), int(end[1])), 4)
        bx = square.right + 10
        for i, label in ((2, "z"), (3, "yaw")):
            for j, (action, color) in enumerate(((state.proposal, _PROPOSAL), (state.sent, _SENT))):
                if action:
                    x = bx + j * 12
                    mid = rect.centery
                    pg.draw.line(screen, color, (x, mid), (x, mid - action[i] * (side / 2)), 8)
            self._text(label, (bx + 6, rect.bottom - 4), self.small, _DIM, anchor="midbottom")
            bx += 40
        self._text("proposal", (bx + 4, rect.top + 6), self.small, _PROPOSAL)
        self._text("sent", (bx + 4, rect.top + 24), self.small, _SENT)

    def _bars(self, state: ActorState, rect) -> None:
        """A stock env's proposal (orange) and sent action (white), one pair of bars per dim."""
        pg, screen = self.pg, self.screen
        n = len(state.proposal)
        step = max(16, (rect.width - 90) // max(1, n))
        mid, half = rect.centery, (rect.height - 24) / 2
        for i in range(n):
            x = rect.left + 10 + i * step
            for j, (action, color) in enumerate(((state.proposal, _PROPOSAL), (state.sent, _SENT))):
                if len(action) == n:
                    pg.draw.line(screen, color, (x + j * 7, mid), (x + j * 7, mid - action[i] * half), 6)
            self._text(f"a{i}", (x + 3, rect.bottom - 2), self.small, _DIM, anchor="midbottom")
        self._text("proposal", (rect.right - 70, rect.top + 6), self.small, _PROPOSAL)
        self._text("sent", (rect.right - 70, rect.top + 24), self.small, _SENT)

    def save(self, path: Path) -> Path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self.pg.image.save(self.screen, str(path))
        return Path(path)

    def close(self) -> None:
        self.pg.display.quit()
