"""The insertion cell's perturbations (the half of `hil.cell.protocol.Cell` faults and
challenge sets use), as a mixin of `InsertionCellEnv`: estimate shift, push, wedge,
camera and light offsets, recapture. Each acts on the MuJoCo model or data the way the
physical fault would; the next `reset()` restores the fixture and the estimate."""

from __future__ import annotations

import math

import mujoco
import numpy as np

from hil.cell.layout import FIXTURE_ESTIMATE
from hil.cell.model import fixture_wall_layout

__all__ = ["CellPerturbations"]


class CellPerturbations:
    """Needs from the env: model, data, geometry, _estimate, _state, _peg_body, _walls,
    _cam_pos0, _light0, _capture() and _frames."""

    def shift_estimate(self, dx: float, dy: float = 0.0, dyaw: float = 0.0) -> None:
        ex, ey, c, sn, eyaw = self._estimate
        if dyaw:
            eyaw += dyaw
            c, sn = math.cos(eyaw), math.sin(eyaw)
        self._estimate = (ex + dx, ey + dy, c, sn, eyaw)
        self._state[FIXTURE_ESTIMATE] = (ex + dx, ey + dy, eyaw)

    def push_peg(self, force_n: tuple[float, float, float]) -> None:
        self.data.xfrc_applied[self._peg_body, :3] = force_n

    def wedge_peg(self) -> None:
        """Close the hole onto the peg (0.3 mm interference, high friction): it sticks where it is."""
        m = self.model
        for gid, (_, pos, size, _) in zip(self._walls, fixture_wall_layout(self.geometry, -0.0003)):
            m.geom_pos[gid] = pos
            m.geom_size[gid] = size
            m.geom_rbound[gid] = float(np.linalg.norm(size))
            m.geom_aabb[gid] = (0.0, 0.0, 0.0, *size)
        m.geom_friction[self._walls, 0] = 2.0
        # The walls now reach past the bounding volumes compiled into the model: without the
        # midphase MuJoCo tests every geom pair, so the new contact is found.
        m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_MIDPHASE

    def clear_perturbations(self) -> None:
        self.data.xfrc_applied[:] = 0.0
        self.model.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_MIDPHASE)

    @property
    def n_cameras(self) -> int:
        return int(self.model.ncam)

    def shift_cameras(self, offsets_m: np.ndarray) -> None:
        self.model.cam_pos[:] = self._cam_pos0 + np.asarray(offsets_m).reshape(self._cam_pos0.shape)
        # Camera poses in `data` are derived at the next step; recompute them now so that a
        # frame captured before it already sees the move.
        mujoco.mj_camlight(self.model, self.data)

    def scale_lights(self, scale: float) -> None:
        self.model.light_diffuse[:] = np.clip(self._light0 * scale, 0, 1)

    def recapture(self) -> dict[str, np.ndarray]:
        self._capture()
        return {k: v.copy() for k, v in self._frames.items()}
