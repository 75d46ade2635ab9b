"""mjx-declutter: interactive perception for decluttering, in JAX and MuJoCo MJX.

Data flows one way (see README "Architecture"):

    scene (MJCF) -> env reset/step (MJX, vmapped) -> rollout -> HER buffer -> DDPG/NoisyNet update
                                  \\-> (epoch end, host) render -> HED -> contour count -> env state
"""
import os as _os

# Perception renders off-screen; EGL works with and without a display. Users may still choose glfw/osmesa.
_os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
