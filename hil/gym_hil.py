"""gym-hil (LeRobot's HIL-SERL envs) under MuJoCo 4: import this module instead of `gym_hil`.

    actor.env_id = "hil.gym_hil:gym_hil/PandaPickCube-v0"

Gymnasium imports the module before the colon in every process of a block, so the envs are
registered and patched wherever they run. gym-hil 0.1.x pins MuJoCo < 3.9; hil runs MuJoCo
4.0.1, where one call changed: `mj_fullM(model, dst, data.qM)` became `mj_fullM(model, data,
dst)` (`MjData.qM` is gone). gym-hil's operational-space controller makes that call in every
step, so this shim recompiles that one function with the new call and rebinds it wherever
gym-hil imported it; with a MuJoCo that still has `qM` it leaves the controller alone. It also
turns the lights' shadows off, as hil's own cell does: on a CPU renderer they cost ~5× (two
128 px cameras, `image_obs=True`: 2 → 11 steps/s); `HIL_GYM_HIL_SHADOWS=1` keeps them. Install gym-hil without its dependencies (they would downgrade MuJoCo):
`pip install --no-deps gym-hil==0.1.14` (README, "Bring your own env").
"""

from __future__ import annotations

import inspect
import os
import sys
import warnings

import mujoco

__all__ = ["PATCHED", "OLD_CALL", "NEW_CALL"]

OLD_CALL = "mujoco.mj_fullM(model, M, data.qM)"
NEW_CALL = "mujoco.mj_fullM(model, data, M)"


def _patch() -> bool:
    """Recompile gym-hil's `opspace` with MuJoCo 4's `mj_fullM`; True when it was needed."""
    import gym_hil  # noqa: F401 - registers gym_hil/* with Gymnasium
    from gym_hil.mujoco_gym_env import MujocoGymEnv

    if not os.environ.get("HIL_GYM_HIL_SHADOWS"):
        init = MujocoGymEnv.__init__

        def without_shadows(self, *args, **kwargs):
            init(self, *args, **kwargs)
            self._model.light_castshadow[:] = 0

        MujocoGymEnv.__init__ = without_shadows
    if hasattr(mujoco.MjData, "qM"):
        return False
    module = sys.modules["gym_hil.controllers.opspace"]  # the package re-exports the function by this name
    old = module.opspace
    source = inspect.getsource(old)
    if OLD_CALL not in source:
        raise ImportError(f"hil.gym_hil: this gym-hil's opspace no longer makes the call the shim rewrites "
                          f"({OLD_CALL}); check whether it needs the shim at all")
    namespace = dict(module.__dict__)
    exec(compile(source.replace(OLD_CALL, NEW_CALL), module.__file__, "exec"), namespace)  # noqa: S102
    new = namespace["opspace"]
    for name, mod in list(sys.modules.items()):
        if (name == "gym_hil" or name.startswith("gym_hil.")) and getattr(mod, "opspace", None) is old:
            mod.opspace = new
    return True


# gym-hil declares float64 bounds on float32 Boxes: Gymnasium's warning about it, twice per env
# and process, says nothing a user can act on.
warnings.filterwarnings("ignore", message=r".*precision lowered by casting to float32", module="gymnasium")
PATCHED = _patch()
