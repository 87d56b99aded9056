"""The teleop window: cameras, who holds authority, wrist force, and the budget left."""

from __future__ import annotations

import numpy as np

from hil.messages import ActorState

__all__ = ["TeleopWindow"]

_COLORS = {"policy": (40, 110, 40), "operator": (30, 80, 170), "estop": (170, 30, 30)}


class TeleopWindow:
    """A small pygame window (320 × 200); works offscreen under SDL's dummy driver."""

    def __init__(self, actor_id: str, size: tuple[int, int] = (320, 200)) -> None:
        import pygame

        self.pg = pygame
        pygame.font.init()
        self.screen = pygame.display.set_mode(size)
        pygame.display.set_caption(f"hil teleop — actor {actor_id}")
        self.font = pygame.font.Font(None, 18)
        self.budget_line = "budget: (no keeper yet)"
        self.frames = 0

    def draw(self, state: ActorState | None, core) -> None:
        pg, screen = self.pg, self.screen
        authority = state.authority if state is not None else "waiting for actor"
        screen.fill(_COLORS.get(authority, (60, 60, 60)))
        x = 4
        if state is not None:
            for name, img in state.images.items():
                surf = pg.surfarray.make_surface(np.ascontiguousarray(img.swapaxes(0, 1)))
                screen.blit(pg.transform.scale(surf, (96, 96)), (x, 4))
                screen.blit(self.font.render(name, True, (255, 255, 255)), (x, 102))
                x += 100
        lines = [f"authority: {authority}" + ("  (you hold it)" if core is not None and core.holding else "")]
        if state is not None:
            lines += [f"episode {state.episode} step {state.step} phase {state.phase}",
                      f"wrist force {state.force_n:5.1f} N" + ("   E-STOP LATCHED" if state.estop else "")]
        lines += [self.budget_line, core.joystick_note if core is not None else ""]
        for i, line in enumerate(lines):
            screen.blit(self.font.render(line, True, (255, 255, 255)), (4, 118 + 16 * i))
        pg.display.flip()
        self.frames += 1

    def close(self) -> None:
        self.pg.display.quit()
