"""What people and cameras see of the insertion cell, as a mixin of `InsertionCellEnv`: the
policy's camera frames, images and marks for the supervisor's window and the live view, and the
simulator's truth that only supervisors get (the fixture's true pose, the part's offset)."""

from __future__ import annotations

import math

import mujoco
import numpy as np

from hil.cell.layout import FIXTURE_ESTIMATE, TCP_IN_FIXTURE
from hil.evaluator import wrap_square_yaw

__all__ = ["CellViews"]


class CellViews:
    """Needs from the env: model, data, cfg, geometry, params, _state, _estimate, _hole_mouth, _tcp,
    _frames, peg_yaw(), and the renderer slots _renderer, _view_renderer, _people_renderers, _optics."""

    def _capture(self) -> None:
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.cfg.cameras.height, self.cfg.cameras.width)
        for cam in self.cfg.cameras.names:
            self._renderer.update_scene(self.data, camera=cam)
            self._frames[cam] = self._renderer.render().copy()

    def render(self):
        if self._view_renderer is None:
            self._view_renderer = mujoco.Renderer(self.model, 240, 320)
        self._view_renderer.update_scene(self.data, camera="front")
        return self._view_renderer.render().copy()

    def render_views(self, names: tuple[str, ...], size: int) -> dict[str, np.ndarray]:
        """Camera images for people (the supervisor's window, the live view): {name: (size, size, 3)
        uint8}, from a renderer of their own, so the policy's cameras, if any, are untouched.
        `size` ≤ 256 (the model's offscreen buffer); shadows are off in the model."""
        r = self._people_renderers.get(size)
        if r is None:
            r = self._people_renderers[size] = mujoco.Renderer(self.model, size, size)
        out = {}
        for cam in names:
            r.update_scene(self.data, camera=cam)
            out[cam] = r.render().copy()
        return out

    def view_marks(self, names: tuple[str, ...], size: int) -> dict[str, dict[str, tuple[float, float]]]:
        """Where, in each camera's (size × size) image, the calibration's estimate of the hole
        mouth and the tool point lie: {camera: {"estimate": (u, v), "tcp": (u, v)}} in pixels
        (u right, v down); a point behind the camera is left out."""
        ex, ey = self._estimate[0], self._estimate[1]
        points = np.array([[ex, ey, self._hole_mouth[2]], self.data.site_xpos[self._tcp]])  # (2, 3) world, m
        out: dict[str, dict[str, tuple[float, float]]] = {}
        for cam in names:
            cid, half_tan = self._camera_optics(cam)
            focal = 0.5 * size / half_tan
            cam_frame = (points - self.data.cam_xpos[cid]) @ self.data.cam_xmat[cid].reshape(3, 3)  # it looks along −z, y up
            out[cam] = {name: (float(size / 2 + focal * x / -z), float(size / 2 - focal * y / -z))
                        for name, (x, y, z) in zip(("estimate", "tcp"), cam_frame.tolist()) if z < -1e-6}
        return out

    def _camera_optics(self, cam: str) -> tuple[int, float]:
        """(camera id, tan of half its vertical field of view), looked up once per camera."""
        if cam not in self._optics:
            cid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, cam)
            self._optics[cam] = (cid, math.tan(math.radians(self.model.cam_fovy[cid]) / 2))
        return self._optics[cam]

    def close(self) -> None:
        for r in (self._renderer, self._view_renderer, *self._people_renderers.values()):
            if r is not None:
                r.close()
        self._renderer = self._view_renderer = None
        self._people_renderers = {}

    def true_state(self) -> np.ndarray:
        """The state vector (25,) with the fixture at its true pose: what a person at the cell
        sees. For supervisors only; policies and rewards never get it."""
        s = self._state.astype(np.float32)
        hx, hy, hyaw = self.params.fixture_pose  # type: ignore[union-attr]
        c, sn = math.cos(hyaw), math.sin(hyaw)
        dx, dy = float(s[0]) - hx, float(s[1]) - hy
        s[FIXTURE_ESTIMATE] = (hx, hy, hyaw)
        # A person sees the part, not the gripper's frame: its yaw against the hole's.
        s[TCP_IN_FIXTURE] = (c * dx + sn * dy, -sn * dx + c * dy, s[2] - self.geometry.hole_depth,
                    wrap_square_yaw(self.peg_yaw() - hyaw))
        return s

    @property
    def part_offset(self) -> tuple[float, float, float]:
        """How this episode's part sits in the gripper (x, y m; yaw rad): simulator truth, for the
        privileged check of `hil cell check` and for supervisors, never for policies."""
        return self.params.part_offset if self.params is not None else (0.0, 0.0, 0.0)
