"""MJCF builder: a Fetch-style 7-DoF arm, a mocap-driven gripper, a table and the object slots of a preset.

Geometry follows gymnasium-robotics Fetch where it matters for the known-answer tasks: the table top is
at z = 0.4 centred at (1.3, 0.75), the gripper points down and is driven by a mocap body welded to it. For push
it starts where FetchPush's does, (1.363, 0.749), at the box's height (FetchPush's fingers rest on the table;
ours stop at the lowest mocap height, 3 mm above it), not at FetchReach's (1.342, 0.749, 0.535).
The push scene's contacts use MuJoCo's default solref/solimp, as FetchPush's box and table do: the stiffer
solref 0.01 of the other presets, at 5 ms steps, makes the 2 kg box hop and tumble under a push.

Scene randomisation (what MJX allows; see docs/design.md "Scene randomisation"). MJX compiles one
collision function per pair of geom *types*, so geom types are fixed at compile time: each object slot
gets one shape from `cfg.shapes`, drawn on the host with `cfg.scene_seed` (stack levels are boxes, so that
stacks can stand; plain stacks may carry any top). Everything else is drawn per episode inside `reset` and
kept in the env state: the geom size (from the slot's role, `draw_range`), the rgba, the mass and the
diagonal inertia of every object, with the constraint weights derived from them (per-env model fields that
`step` writes into the MJX model under vmap), plus the poses. MJX builds box collision geometry from
`geom_size` at run time, so per-env sizes collide correctly. Each slot is compiled at its role's largest size
(`max_size`), so `geom_rbound` (the MJX broad phase and MuJoCo C's) is conservative.

Placement and occlusion (docs/design.md): covered stacks (a flat bottom box under a wider one the 45° camera
cannot see under) and objects behind stacks on the camera ray; `grid` and `tiling` lay out the cells.

Collision filtering (contype/conaffinity bits): table 1/0, objects 1/3, robot colliders 2/0. Hence
objects touch the table, each other and the robot colliders (forearm, palm, fingers); robot links never
touch each other or the table; every other robot geom is visual only.
"""
import dataclasses
from typing import List, Tuple

import numpy as np

from mjx_declutter.config import EnvConfig

TABLE_POS = (1.3, 0.75)  # table centre (x, y), Fetch
TABLE_HALF = (0.25, 0.35)  # table top half extents (x, y), Fetch
TABLE_TOP = 0.4  # table top height, Fetch
BASE_POS = (0.75, 0.75)  # robot base (x, y): the table edge opposite the camera
SHOULDER_Z = 0.8  # shoulder pan axis height
UPPER_ARM, FOREARM, WRIST_TO_GRIP = 0.45, 0.4, 0.15  # link lengths (m)
GRIP_DOWN_QUAT = (0.70710678, 0.0, 0.70710678, 0.0)  # gripper approach axis (body x) -> world -z
FINGER_RANGE = (0.0, 0.05)  # finger slide range (m); 0 is closed
FINGER_HALF_LENGTH = 0.025  # fingertips reach this far below the grip point
# push: FetchPush's initial gripper xy (gripper_extra_height 0: at the box, not FetchReach's 0.535 m), at the
# lowest mocap height (env._grip_lo: fingertips 3 mm above the table, over the box's lower 47 mm).
GRIPPER_INIT = {"reach": (1.34, 0.75, 0.6), "push": (1.3629, 0.7491, TABLE_TOP + FINGER_HALF_LENGTH + 0.003),
                "declutter": (1.3, 0.75, 0.7)}
# Contact softness (default class): FetchPush's box and table use MuJoCo's defaults; the decluttering presets
# keep the stiffer contacts their stacks were tuned with.
CONTACT_SOL = {"push": ("0.02 1", "0.9 0.95 0.001")}
CONTACT_SOL_DEFAULT = ("0.01 1", "0.95 0.99 0.001")
ARM_JOINTS = ("shoulder_pan", "shoulder_lift", "upperarm_roll", "elbow_flex", "forearm_roll",
              "wrist_flex", "wrist_roll")
# An elbow-up configuration near the declutter start; the env settles the arm onto the mocap from here.
ARM_QPOS_GUESS = (0.0, -0.62, 0.0, 1.88, 0.0, 0.31, 0.0)
# scene_cam sits on the 45° line through the table centre, on the side opposite the arm. At 4:3 the table
# top's width binds: 1.04 m and 35° put the near corners at 96% of the half-width (tests/test_physics.py
# checks all four corners are in view). Vertically the top spans 56% of the image, centred, which leaves
# room above the far edge for stacks. (Was 1.15 m / 45°: the top filled 65% of the width.)
CAMERA_DISTANCE = 1.04  # scene_cam distance from the table centre along the 45° line (m)
CAMERA_FOVY = 35.0  # degrees
PARK_X = 3.0  # x of the first parking place (scene_cam is at x = 2.04; park_xy)


@dataclasses.dataclass(frozen=True)
class Slot:
    """One object slot: its compile-time shape and its role in the per-episode layout."""
    shape: str  # box | sphere | capsule
    role: str  # lower (in a stack, under its top: occluded) | top (of a stack) | free | behind (a stack's shadow)
    stack: int  # stack index, -1 if not in a stack
    level: int  # 0 = bottom of its stack; 0 for free and behind objects
    anchor: int = -1  # behind objects: the stack they hide behind; -1 otherwise


def slots(cfg: EnvConfig) -> List[Slot]:
    """Object slots in id order: registered occluded first, then registered unoccluded, then the rest.

    Registered occluded objects are lower stack objects, bottom levels first (the most hidden ones);
    unoccluded ones are free objects first, then stack tops (thesis §5.1: two occluded and one unoccluded
    registered object by default). Objects behind stacks are never registered.
    """
    rng = np.random.default_rng(cfg.scene_seed)
    n_free = cfg.n_objects - cfg.n_stacks * cfg.stack_height
    n_behind = cfg.n_behind if cfg.task == "declutter" else 0
    lower = [(s, l, -1) for s in range(cfg.n_stacks) for l in range(cfg.stack_height - 1)]
    tops = [(s, cfg.stack_height - 1, -1) for s in range(cfg.n_stacks)]
    lower.sort(key=lambda sl: (sl[1], sl[0]))
    free = [(-1, 0, -1)] * (n_free - n_behind)
    behind = [(-1, 0, k) for k in range(n_behind)]
    unoccluded = free + tops
    n_occ = cfg.n_registered_occluded if cfg.task == "declutter" else 0
    n_reg = cfg.n_registered if cfg.task == "declutter" else 0
    n_unocc = max(0, n_reg - n_occ)
    ordered = lower[:n_occ] + unoccluded[:n_unocc] + lower[n_occ:] + unoccluded[n_unocc:] + behind
    out = []
    for s, l, a in ordered:
        if a >= 0:
            role = "behind"
        else:
            role = "free" if s < 0 else ("top" if l == cfg.stack_height - 1 else "lower")
        # Covered stacks are boxes (a sphere or capsule on a box rolls off a wide one and cannot cover it): the
        # bottom one flat, the one on it wider. Plain stacks (stack_cover = 0) have a box base and any top.
        if cfg.task == "push" or (s >= 0 and (l == 0 or cfg.stack_cover > 0)):
            shape = "box"
        else:
            shape = str(rng.choice(list(cfg.shapes)))
        out.append(Slot(shape=shape, role=role, stack=s, level=l, anchor=a))
    return out


def size_kind(cfg: EnvConfig, slot: Slot) -> str:
    """How `env.reset` draws the slot's size: base (stack bottom), cover (level 1), upper (levels >= 2),
    behind or free. Plain stacks (stack_cover = 0) draw like free objects."""
    if slot.stack >= 0 and cfg.stack_cover > 0:
        return ("base", "cover", "upper")[min(slot.level, 2)]
    return "behind" if slot.role == "behind" else "free"


def draw_range(cfg: EnvConfig, slot: Slot) -> Tuple[np.ndarray, np.ndarray]:
    """Per-dimension (lo, hi) of the uniform draw behind the slot's size (see env._sample_scene).

    free/behind: a box's half extents; a sphere's radius is dim 0; a capsule's (radius, half-length) are
    0.75 x dims 0, 1. base: half footprint x, y and half height. upper: a box's half extents. cover: dim 2
    is the half height (its footprint is the base's plus the overhang, so dims 0, 1 are unused).
    """
    kind = size_kind(cfg, slot)
    if kind == "base":
        lo, hi = zip(cfg.base_size, cfg.base_size, cfg.base_half_height)
    elif kind in ("cover", "upper"):
        lo, hi = zip(*[cfg.cover_half_height] * 3)
    elif kind == "behind":
        lo, hi = zip(*[cfg.behind_size] * 3)
    else:
        lo, hi = zip(*[cfg.free_size] * 3)
    return np.array(lo, np.float32), np.array(hi, np.float32)


def max_size(cfg: EnvConfig, slot: Slot) -> np.ndarray:
    """The largest geom_size the slot can take (compiled into the model: a conservative rbound)."""
    lo, hi = draw_range(cfg, slot)
    if size_kind(cfg, slot) == "cover":
        xy = cfg.base_size[1] + 2 * cfg.stack_cover * cfg.base_half_height[1]
        return np.array([xy, xy, hi[2]], np.float32)
    return {"box": hi, "sphere": np.array([hi[0], 0, 0]),
            "capsule": 0.75 * np.array([hi[0], hi[1], 0])}[slot.shape].astype(np.float32)


def footprint_radius(shape: str, size: np.ndarray) -> float:
    """Radius of the circle around an object's footprint at any yaw (boxes upright, capsules lying)."""
    return {"box": float(np.hypot(size[0], size[1])), "sphere": float(size[0]),
            "capsule": float(size[0] + size[1])}[shape]


def grid(cfg: EnvConfig) -> Tuple[np.ndarray, float]:
    """Centres (n_cells, 2) of the spawn grid, row-major in (x, y), and the cell size.

    A cell holds one stack or one free object at any yaw with cfg.cell_margin to spare on each side.
    """
    radius = max([footprint_radius(sl.shape, max_size(cfg, sl)) for sl in slots(cfg)] + [0.0])
    cell = 2 * (radius + cfg.cell_margin)
    hx, hy = cfg.spawn_half_extent
    nx, ny = max(1, int(2 * hx // cell)), max(1, int(2 * hy // cell))
    xs = TABLE_POS[0] + (np.arange(nx) - (nx - 1) / 2) * cell
    ys = TABLE_POS[1] + (np.arange(ny) - (ny - 1) / 2) * cell
    centres = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
    return centres, cell


def tiling(cfg: EnvConfig) -> Tuple[np.ndarray, np.ndarray]:
    """Two tilings of the grid into clusters and singles: pairs (2, n_pairs, 2) and singles (2, n_singles).

    A pair is (stack cell, behind cell): two neighbours along x, the stack's on the camera side (+x), so an
    object behind the stack lies between it and the arm. Each y-row is cut into pairs from the camera side
    (tiling 0) or, when the row has an odd number of cells, from one cell further back (tiling 1); `reset`
    picks a tiling per row. Raises ValueError when the preset does not fit.
    """
    centres, cell = grid(cfg)
    nx = len(np.unique(centres[:, 0]))
    ny = len(centres) // nx
    idx = np.arange(nx * ny).reshape(nx, ny)  # [ix, iy], centres are row-major in (x, y)
    pairs, singles = [], []
    for shift in (0, nx % 2):
        cols = list(range(nx - 1 - shift, 0, -2))  # stack columns, from the camera side
        used = {c for c in cols} | {c - 1 for c in cols}
        pairs.append([(idx[c, j], idx[c - 1, j]) for j in range(ny) for c in cols])
        singles.append([idx[c, j] for j in range(ny) for c in range(nx) if c not in used])
    pairs = np.array(pairs, np.int32).reshape(2, -1, 2)
    singles = np.array(singles, np.int32).reshape(2, -1)
    n_free = cfg.n_objects - cfg.n_stacks * cfg.stack_height - (cfg.n_behind if cfg.task == "declutter" else 0)
    n_pairs, n_singles = pairs.shape[1], singles.shape[1]
    if cfg.n_stacks > n_pairs or n_free > n_singles + 2 * (n_pairs - cfg.n_stacks):
        raise ValueError(f"the spawn area holds {n_pairs} stack cells and {n_singles} single cells of "
                         f"{cell:.3f} m; {cfg.n_stacks} stacks and {n_free} free objects do not fit "
                         f"(enlarge spawn_half_extent or shrink the sizes)")
    return pairs, singles


def _object_xml(i: int, slot: Slot, cfg: EnvConfig) -> str:
    # Compiled at the slot's largest size (conservative rbound); per-episode sizes replace geom_size.
    size = " ".join(f"{v:.6g}" for v in max_size(cfg, slot)[:{"box": 3, "sphere": 1, "capsule": 2}[slot.shape]])
    # Park slots far apart below the table until reset places them (keeps the compiled state sane).
    px, py = park_xy(i + 1)[i]
    return f"""
      <body name="obj{i}" pos="{px} {py} 0.1">
        <freejoint name="obj{i}_free"/>
        <inertial pos="0 0 0" mass="0.1" diaginertia="1e-4 1e-4 1e-4"/>
        <geom name="obj{i}_geom" type="{slot.shape}" size="{size}" contype="1" conaffinity="3"
              condim="3" friction="1 0.005 0.0001" group="0" rgba="0.6 0.6 0.6 1"/>
      </body>"""


def park_xy(n: int) -> np.ndarray:
    """(n, 2) xy of each object's parking place, 0.2 m apart in a row behind scene_cam (out of its view) and
    over a metre beyond the gripper's workspace. An object that leaves the table rests there (env.step)."""
    return np.stack([PARK_X + 0.2 * np.arange(n), np.zeros(n)], -1)


def camera_pos() -> np.ndarray:
    """World position of scene_cam."""
    c45 = np.cos(np.pi / 4) * CAMERA_DISTANCE
    return np.array([TABLE_POS[0] + c45, TABLE_POS[1], TABLE_TOP + c45])


def build_mjcf(cfg: EnvConfig) -> str:
    """The MJCF string of the scene for `cfg` (objects parked; `env.reset` places them)."""
    objects = "".join(_object_xml(i, sl, cfg) for i, sl in enumerate(slots(cfg)))
    gx, gy, gz = GRIPPER_INIT[cfg.task]
    solref, solimp = CONTACT_SOL.get(cfg.task, CONTACT_SOL_DEFAULT)
    cx, cy = TABLE_POS
    cam_pos = " ".join(f"{v:.4f}" for v in camera_pos())
    numeric = (f'<numeric name="max_geom_pairs" data="{cfg.max_geom_pairs}"/>'
               f'<numeric name="max_contact_points" data="{cfg.max_contact_points}"/>')
    arm = 'contype="0" conaffinity="0" group="1"'
    col = 'contype="2" conaffinity="0" group="1"'  # robot colliders: touch objects only
    return f"""
  <mujoco model="mjx_declutter_{cfg.task}_{cfg.preset}">
    <compiler angle="radian" autolimits="true"/>
    <option timestep="{cfg.timestep}" iterations="{cfg.solver_iterations}"
            ls_iterations="{cfg.ls_iterations}" integrator="implicitfast" cone="pyramidal">
      <flag eulerdamp="disable"/>
    </option>
    <custom>{numeric}</custom>
    <visual><global offwidth="1280" offheight="960"/></visual>
    <default>
      <joint damping="2" armature="0.05"/>
      <geom solref="{solref}" solimp="{solimp}"/>
    </default>
    <asset>
      <texture name="grid" type="2d" builtin="checker" rgb1="0.9 0.9 0.9" rgb2="0.8 0.8 0.8"
               width="64" height="64"/>
      <material name="floor" texture="grid" texrepeat="8 8"/>
      <material name="table" rgba="0.55 0.42 0.3 1" specular="0.1"/>
      <material name="robot" rgba="0.85 0.85 0.85 1" specular="0.4" shininess="0.5"/>
    </asset>
    <worldbody>
      <light pos="1.3 0.75 2.5" dir="0 0 -1" directional="true" diffuse="0.7 0.7 0.7"/>
      <geom name="floor" type="plane" size="3 3 0.1" material="floor" contype="0" conaffinity="0" group="0"/>
      <body name="table" pos="{cx} {cy} 0">
        <geom name="table_top" type="plane" pos="0 0 {TABLE_TOP}" size="{TABLE_HALF[0]} {TABLE_HALF[1]} 0.05"
              material="table" contype="1" conaffinity="0" condim="3" group="0"/>
        <geom name="table_body" type="box" pos="0 0 {TABLE_TOP / 2 - 0.001}"
              size="{TABLE_HALF[0]} {TABLE_HALF[1]} {TABLE_TOP / 2}" material="table"
              contype="0" conaffinity="0" group="0"/>
      </body>
      <camera name="scene_cam" pos="{cam_pos}" xyaxes="0 1 0 -0.70710678 0 0.70710678" fovy="{CAMERA_FOVY}"/>
      <body name="robot_base" pos="{BASE_POS[0]} {BASE_POS[1]} 0">
        <geom name="pedestal" type="box" pos="0 0 {SHOULDER_Z / 2}" size="0.08 0.08 {SHOULDER_Z / 2}"
              material="robot" {arm}/>
        <body name="shoulder_pan_link" pos="0 0 {SHOULDER_Z}" gravcomp="1">
          <joint name="shoulder_pan" type="hinge" axis="0 0 1"/>
          <geom type="capsule" fromto="0 0 -0.03 0 0 0.03" size="0.06" material="robot" {arm}/>
          <body name="shoulder_lift_link" pos="0.05 0 0" gravcomp="1">
            <joint name="shoulder_lift" type="hinge" axis="0 1 0"/>
            <inertial pos="0 0 0" mass="0.3" diaginertia="1e-3 1e-3 1e-3"/>
            <body name="upperarm_roll_link" gravcomp="1">
              <joint name="upperarm_roll" type="hinge" axis="1 0 0"/>
              <geom type="capsule" fromto="0 0 0 {UPPER_ARM} 0 0" size="0.045" material="robot" {arm}/>
              <body name="elbow_flex_link" pos="{UPPER_ARM} 0 0" gravcomp="1">
                <joint name="elbow_flex" type="hinge" axis="0 1 0"/>
                <inertial pos="0 0 0" mass="0.3" diaginertia="1e-3 1e-3 1e-3"/>
                <body name="forearm_roll_link" gravcomp="1">
                  <joint name="forearm_roll" type="hinge" axis="1 0 0"/>
                  <geom name="forearm" type="capsule" fromto="0.04 0 0 {FOREARM} 0 0" size="0.035"
                        material="robot" {col}/>
                  <body name="wrist_flex_link" pos="{FOREARM} 0 0" gravcomp="1">
                    <joint name="wrist_flex" type="hinge" axis="0 1 0"/>
                    <inertial pos="0 0 0" mass="0.3" diaginertia="1e-3 1e-3 1e-3"/>
                    <body name="wrist_roll_link" gravcomp="1">
                      <joint name="wrist_roll" type="hinge" axis="1 0 0"/>
                      <geom type="capsule" fromto="0 0 0 {WRIST_TO_GRIP - 0.085} 0 0" size="0.03"
                            material="robot" {arm}/>
                      <body name="gripper" pos="{WRIST_TO_GRIP} 0 0" gravcomp="1">
                        <site name="grip" size="0.005" rgba="1 0 0 1" group="3"/>
                        <geom name="palm" type="box" pos="-0.055 0 0" size="0.02 0.06 0.02"
                              material="robot" {col}/>
                        <body name="left_finger" pos="-0.005 0 0" gravcomp="1">
                          <joint name="left_finger" type="slide" axis="0 1 0"
                                 range="{FINGER_RANGE[0]} {FINGER_RANGE[1]}"
                                 damping="5" armature="0.01"/>
                          <geom name="left_finger_geom" type="box" pos="0 0.006 0" size="0.03 0.006 0.012"
                                mass="0.1" material="robot" {col}/>
                        </body>
                        <body name="right_finger" pos="-0.005 0 0" gravcomp="1">
                          <joint name="right_finger" type="slide" axis="0 -1 0"
                                 range="{FINGER_RANGE[0]} {FINGER_RANGE[1]}"
                                 damping="5" armature="0.01"/>
                          <geom name="right_finger_geom" type="box" pos="0 -0.006 0" size="0.03 0.006 0.012"
                                mass="0.1" material="robot" {col}/>
                        </body>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
      <body name="mocap" mocap="true" pos="{gx} {gy} {gz}" quat="{' '.join(map(str, GRIP_DOWN_QUAT))}">
        <geom type="box" size="0.005 0.005 0.005" rgba="0 0.5 1 0.3" contype="0" conaffinity="0" group="3"/>
      </body>
      {objects}
    </worldbody>
    <equality>
      <weld name="grip_weld" body1="mocap" body2="gripper" relpose="0 0 0 1 0 0 0" solref="0.02 1"/>
    </equality>
    <actuator>
      <position name="left_finger" joint="left_finger" kp="300" ctrlrange="{FINGER_RANGE[0]} {FINGER_RANGE[1]}"/>
      <position name="right_finger" joint="right_finger" kp="300" ctrlrange="{FINGER_RANGE[0]} {FINGER_RANGE[1]}"/>
    </actuator>
  </mujoco>
  """
