"""hil: a human-in-the-loop online RL harness for a simulated robot insertion cell.

Core vocabulary lives here (config, the cell, the safety projection, the
evaluator); `hil.actors`, `hil.learner`, `hil.rewards`, `hil.resets`,
`hil.operator` and `hil.budgets` build on it.
"""

import os

# Offscreen rendering without a display: EGL (Mesa llvmpipe on CPU) unless the user chose.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

__version__ = "0.1.0"
ENV_ID = "hil/InsertionCell-v0"  # the insertion cell's Gymnasium id: every module names it through this
__all__ = ["__version__", "ENV_ID"]


def _register() -> None:
    """`import hil; gym.make(hil.ENV_ID)` works: a string entry point, so MuJoCo loads only on make."""
    import gymnasium as gym

    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="hil.cell.env:InsertionCellEnv")


_register()
