"""mjx-declutter: interactive perception for decluttering, in JAX and MuJoCo MJX.

Data flows one way (see README "Architecture"):

    scene (MJCF) -> env reset/step (MJX, vmapped) -> rollout -> HER buffer -> DDPG/NoisyNet update
                                  \\-> (epoch end, host) render -> HED -> contour count -> env state
"""

__version__ = "0.1.0"
