"""Visible objects counted by casting rays from the scene camera: a JAX stand-in for the segmentation render.

The EGL segmentation render (render.py) says which objects the static camera sees, but it runs on the host, so
the perception loop can measure only the episodes it plays itself. This module casts one ray per pixel of a
coarse image (``rows`` x ``rows * 4 / 3``, the render's aspect) through the pinhole of ``scene_cam`` with
``mjx.ray``, with the robot's geom group left out as the render leaves it out, and counts the objects that at
least ``min_rays`` rays hit first. It is pure JAX, so ``DeclutterEnv.step`` can count every step inside the
compiled epoch (``EnvConfig.ray_count``; docs/perception.md, "Ray-cast count").

    counter = RayCounter(mj_model, rows=48)
    n_visible = counter(model, data)     # model: the per-env mjx.Model (object sizes), data: its mjx.Data

The camera is fixed to the world body, so the ray origins and directions are constants built once on the host.
A coarse grid can miss a sliver that the 240x320 render shows: tests/test_raycount.py bounds the disagreement
with the render on random scenes.
"""
from __future__ import annotations

import mujoco
import numpy as np
from mujoco import mjx
import jax
import jax.numpy as jnp

from mjx_declutter.camera import CAMERA, MIN_PIXELS, REF_AREA, ROBOT_GROUP, fixed_on_world, pinhole


def camera_rays(mj_model: mujoco.MjModel, rows: int, cols: int, camera: str = CAMERA):
    """Origin (3,) and unit directions (rows * cols, 3) of the pixel-centre rays of `camera` (world frame)."""
    cam = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if cam < 0:
        raise ValueError(f"scene has no camera named {camera!r}")
    if not fixed_on_world(mj_model, cam):
        raise ValueError(f"camera {camera!r} must be fixed to the world body for constant rays")
    pos, rot, f = pinhole(mj_model, cam, rows)
    v, u = np.meshgrid(np.arange(rows) + 0.5, np.arange(cols) + 0.5, indexing="ij")
    local = np.stack([u - cols / 2, rows / 2 - v, -np.full_like(u, f)], -1).reshape(-1, 3)  # x right, y up, -z
    world = local @ rot.T
    return pos, world / np.linalg.norm(world, axis=-1, keepdims=True)


class RayCounter:
    """``counter(model, data) -> float32 ()``: objects hit first by at least ``min_rays`` camera rays.

    Pure and unbatched (vmap for a batch). ``rows`` sets the grid (columns = rows * 4 / 3); ``min_rays``
    defaults to the render's 10-pixels-at-240x320 threshold scaled to the grid, and never less than 1.
    """

    def __init__(self, mj_model: mujoco.MjModel, obj_geom: np.ndarray, rows: int = 48,
                 min_rays: float | None = None):
        if rows < 3:
            raise ValueError(f"ray rows must be >= 3, got {rows}")
        cols = int(round(rows * 4 / 3))
        self.rows, self.cols = rows, cols
        self.origin, self.dirs = camera_rays(mj_model, rows, cols)
        self.obj_geom = np.asarray(obj_geom, np.int32)
        scaled = MIN_PIXELS * rows * cols / REF_AREA
        self.min_rays = max(1.0, scaled) if min_rays is None else float(min_rays)
        groups = [1] * mujoco.mjNGROUP
        groups[ROBOT_GROUP] = 0
        self.geomgroup = tuple(groups)

    def hits(self, model: mjx.Model, data: mjx.Data) -> jax.Array:
        """Geom id each ray hits first (-1: none): int (rows * cols,)."""
        origin = jnp.asarray(self.origin, data.geom_xpos.dtype)
        cast = lambda v: mjx.ray(model, data, origin, v, self.geomgroup)[1]
        return jax.vmap(cast)(jnp.asarray(self.dirs, data.geom_xpos.dtype))

    def rays_per_object(self, model: mjx.Model, data: mjx.Data) -> jax.Array:
        """Rays whose first hit is each object: int (n_objects,)."""
        ids = self.hits(model, data)
        return (ids[:, None] == jnp.asarray(self.obj_geom)[None]).sum(0)

    def __call__(self, model: mjx.Model, data: mjx.Data) -> jax.Array:
        return (self.rays_per_object(model, data) >= self.min_rays).sum().astype(jnp.float32)
