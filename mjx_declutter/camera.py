"""The scene camera's conventions, shared by the host renderer (render.py) and the ray-cast count (raycount.py).

Both look through the same pinhole of `scene_cam` with the robot's geom group hidden, and both state their
thresholds at one reference image size, so these live below either of them (env.py reaches raycount without
the renderer or OpenCV).
"""
from __future__ import annotations

import mujoco
import numpy as np

CAMERA = "scene_cam"  # the static camera opposite the arm, pitched 45° (scene.py)
ROBOT_GROUP = 1  # geom group of the arm and gripper (docs/design.md, scene conventions)
REF_AREA = 240 * 320  # the image area that pixel thresholds (visible objects, contour areas) are stated at
MIN_PIXELS = 10.0  # pixels an object must show at REF_AREA to count as visible (scaled with the image area)


def fixed_on_world(model: mujoco.MjModel, camera: int, lights: bool = False) -> bool:
    """Camera ``camera`` (and, with ``lights``, every light) is fixed to the world body: its pose is a constant of
    the model, so host code may compute it once (ray origins, the ray tracer's poses, a randomised look)."""
    fixed = mujoco.mjtCamLight.mjCAMLIGHT_FIXED
    ok = model.cam_bodyid[camera] == 0 and model.cam_mode[camera] == fixed
    return bool(ok and (not lights or ((model.light_bodyid == 0).all() and (model.light_mode == fixed).all())))


def pinhole(model: mujoco.MjModel, camera: int, height: int):
    """World position (3,), rotation (3, 3; columns: camera x right, y up, z back) and focal length in pixels of
    an image `height` rows tall, for `camera` at the model's reference pose."""
    d = mujoco.MjData(model)
    mujoco.mj_forward(model, d)
    f = 0.5 * height / np.tan(np.radians(model.cam_fovy[camera]) / 2)
    return d.cam_xpos[camera].copy(), d.cam_xmat[camera].reshape(3, 3).copy(), f
