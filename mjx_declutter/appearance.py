"""Domain randomisation of the scene's appearance, the thesis's future work (chapter 10): per-env lighting, table
and floor colours and a small camera jitter, drawn at reset from the env's key and applied the same way by both
renderers (render.BatchRenderer through MuJoCo C's model, render.MjxBatchRenderer through the MJX model and
data). Physics never reads it: a scene steps the same at every level.

Levels (EnvConfig.randomize):

- ``none``: the asset files' look (the default; the env state has no ``look``).
- ``light``: each light's direction tilted up to LIGHT_TILT from the asset's, its diffuse intensity scaled by
  LIGHT_GAIN, and an ambient term drawn from AMBIENT. Geometry is untouched, so segmentations are those of
  ``none``.
- ``full``: ``light``, plus the table's and floor's material colours drawn in HSV (TABLE_HSV, FLOOR_HSV; the
  floor's grid texture is tinted by it) and the camera moved up to CAMERA_SHIFT along each axis and turned up to
  CAMERA_TURN about a random axis. Objects' colours are EnvConfig.randomize_color's, as at every level.

The look has its own random stream (``fold_in`` of the reset key), so the scenes (objects, sizes, poses, goals)
of a key are the same at every level. Contours are still counted inside the nominal camera's table region: the
camera jitter moves the table's edges a few pixels, within render.RenderConfig.roi_margin at 240x320. The
ray-cast count (raycount.py) casts from the nominal camera.
"""
from __future__ import annotations

from typing import Dict

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_declutter.camera import CAMERA, fixed_on_world
from mjx_declutter.config import RANDOMIZE as LEVELS

SALT = 0x100C  # the look's stream: jax.random.fold_in(reset key, SALT)
LIGHT_TILT = np.deg2rad(25.0)  # largest tilt of a light's direction from the asset's
LIGHT_GAIN = (0.6, 1.3)  # diffuse intensity x U(LIGHT_GAIN)
AMBIENT = (0.0, 0.3)  # ambient grey level, U(AMBIENT)
TABLE_HSV = ((0.0, 0.1, 0.3), (1.0, 0.6, 0.8))  # lower, upper bounds of hue, saturation, value
FLOOR_HSV = ((0.0, 0.0, 0.4), (1.0, 0.4, 1.0))
CAMERA_SHIFT = 0.015  # m, per axis
CAMERA_TURN = np.deg2rad(1.5)
MATERIALS = ("table", "floor")  # the asset files' material names that `full` recolours


class Look:
    """The randomised look of one scene model at one level: ``sample`` draws it (pure, jittable, unbatched), and
    ``write_mujoco`` / ``mjx_model`` / ``mjx_camera_light`` apply it. A look is a dict of arrays, kept in
    ``state.info["look"]``: light_dir, light_diffuse, light_ambient (nlight, 3) and, at ``full``, mat_rgba (2, 4)
    of MATERIALS, cam_pos (3) and cam_quat (4) of the scene camera."""

    def __init__(self, mj_model: mujoco.MjModel, level: str):
        if level not in LEVELS[1:]:
            raise ValueError(f"randomize must be one of {LEVELS}, got {level!r} (none builds no Look)")
        m = mj_model
        self.camera = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA)
        if not fixed_on_world(m, self.camera, lights=True):
            raise ValueError("randomize needs the camera and lights fixed on the world body")
        self.level = level
        self.mats = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_MATERIAL, n) for n in MATERIALS], np.int32)
        dirs = m.light_dir / np.linalg.norm(m.light_dir, axis=-1, keepdims=True)
        self._base = {"light_dir": dirs.astype(np.float32), "light_diffuse": m.light_diffuse.astype(np.float32),
                      "cam_pos": m.cam_pos[self.camera].astype(np.float32),
                      "cam_quat": m.cam_quat[self.camera].astype(np.float32)}
        self._light_pos = m.light_pos.astype(np.float32)

    def sample(self, key: jax.Array) -> Dict[str, jax.Array]:
        b, n = self._base, len(self._base["light_dir"])
        k = jax.random.split(key, 8)
        tilt = jax.vmap(lambda kk: _random_turn(kk, LIGHT_TILT))(jax.random.split(k[0], n))
        gain = jax.random.uniform(k[1], (n, 1), minval=LIGHT_GAIN[0], maxval=LIGHT_GAIN[1])
        ambient = jax.random.uniform(k[2], (n, 1), minval=AMBIENT[0], maxval=AMBIENT[1])
        look = {"light_dir": jnp.einsum("nij,nj->ni", tilt, jnp.asarray(b["light_dir"])),
                "light_diffuse": jnp.asarray(b["light_diffuse"]) * gain,
                "light_ambient": jnp.broadcast_to(ambient, (n, 3))}
        if self.level == "full":
            hsv = jnp.stack([jax.random.uniform(kk, (3,), minval=jnp.array(lo), maxval=jnp.array(hi))
                             for kk, (lo, hi) in zip(k[3:5], (TABLE_HSV, FLOOR_HSV))])
            look["mat_rgba"] = jnp.concatenate([hsv_to_rgb(hsv), jnp.ones((2, 1))], -1)
            look["cam_pos"] = jnp.asarray(b["cam_pos"]) + jax.random.uniform(k[5], (3,), minval=-CAMERA_SHIFT,
                                                                              maxval=CAMERA_SHIFT)
            look["cam_quat"] = quat_mul(_mat_to_quat(_random_turn(k[6], CAMERA_TURN)), jnp.asarray(b["cam_quat"]))
        return look

    # ------------------------------------------------------------------ MuJoCo C (the EGL renderer)
    def write_mujoco(self, look: Dict[str, np.ndarray], mj_model: mujoco.MjModel) -> None:
        """Host: one env's look (NumPy) into a MuJoCo C model; mj_forward then places the camera and lights."""
        mj_model.light_dir[:] = look["light_dir"]
        mj_model.light_diffuse[:] = look["light_diffuse"]
        mj_model.light_ambient[:] = look["light_ambient"]
        if "mat_rgba" in look:
            mj_model.mat_rgba[self.mats] = look["mat_rgba"]
            mj_model.cam_pos[self.camera] = look["cam_pos"]
            mj_model.cam_quat[self.camera] = look["cam_quat"]

    # ------------------------------------------------------------------ MJX (the Warp ray tracer)
    def mjx_model(self, m, look: Dict[str, jax.Array]):
        """The MJX model with one env's light intensities and material colours (batched under vmap)."""
        fields = {"light_diffuse": look["light_diffuse"].astype(m.light_diffuse.dtype),
                  "light_ambient": look["light_ambient"].astype(m.light_ambient.dtype),
                  "light_dir": look["light_dir"].astype(m.light_dir.dtype)}
        if "mat_rgba" in look:
            fields["mat_rgba"] = m.mat_rgba.at[self.mats].set(look["mat_rgba"].astype(m.mat_rgba.dtype))
        return m.replace(**fields)

    def mjx_camera_light(self, look: Dict[str, jax.Array], cam_xpos, cam_xmat, light_xpos, light_xdir):
        """The world poses of the cameras and lights (MJX data's cam_xpos (ncam, 3), cam_xmat (ncam, 3, 3),
        light_xpos and light_xdir (nlight, 3)) under one env's look: what mj_forward gives MuJoCo C from
        write_mujoco's model, for a camera and lights fixed on the world body."""
        cam_xpos, cam_xmat = jnp.asarray(cam_xpos), jnp.asarray(cam_xmat)
        f = cam_xpos.dtype
        light_xdir = jnp.asarray(look["light_dir"]).astype(f)
        if "cam_pos" in look:
            cam_xpos = cam_xpos.at[self.camera].set(jnp.asarray(look["cam_pos"], f))
            cam_xmat = cam_xmat.at[self.camera].set(quat_to_mat(jnp.asarray(look["cam_quat"])).astype(f))
        return cam_xpos, cam_xmat, jnp.asarray(self._light_pos, f), light_xdir


def hsv_to_rgb(hsv: jax.Array) -> jax.Array:
    """(…, 3) HSV in [0, 1] to RGB in [0, 1]."""
    h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    k = (jnp.array([5.0, 3.0, 1.0]) + h[..., None] * 6.0) % 6.0
    return v[..., None] - v[..., None] * s[..., None] * jnp.clip(jnp.minimum(k, 4.0 - k), 0.0, 1.0)


def quat_to_mat(q: jax.Array) -> jax.Array:
    """A unit quaternion (w, x, y, z), MuJoCo's order, as its rotation matrix."""
    w, x, y, z = q / jnp.linalg.norm(q)
    return jnp.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _random_turn(key: jax.Array, max_angle: float) -> jax.Array:
    """A rotation matrix about a uniformly random axis by an angle uniform in [0, max_angle] (Rodrigues)."""
    k_axis, k_angle = jax.random.split(key)
    axis = jax.random.normal(k_axis, (3,))
    axis = axis / jnp.linalg.norm(axis)
    angle = jax.random.uniform(k_angle, (), maxval=max_angle)
    kx = jnp.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return jnp.eye(3) + jnp.sin(angle) * kx + (1 - jnp.cos(angle)) * kx @ kx


def _mat_to_quat(r: jax.Array) -> jax.Array:
    """The unit quaternion (w, x, y, z) of a rotation of less than 180 degrees (w > 0)."""
    w = jnp.sqrt(jnp.maximum(1.0 + r[0, 0] + r[1, 1] + r[2, 2], 1e-12)) / 2
    return jnp.array([w, (r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w), (r[1, 0] - r[0, 1]) / (4 * w)])


def quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    """The quaternion product a b (rotate by b, then by a), (w, x, y, z), MuJoCo's order."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return jnp.array([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                      aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw])
