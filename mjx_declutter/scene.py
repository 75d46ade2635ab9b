"""MJCF builder: the fixed parts in assets/ (a Fetch-style 7-DoF arm, a mocap-driven gripper, a table, the
camera) and the object slots of a preset.

The asset files are MJCF templates: every number that other code reads (TABLE_POS, TABLE_TOP, FINGER_RANGE,
camera_pos, ...) stays a constant here and fills a ${...} placeholder, so it is written once; ARM_JOINTS is
read from arm.xml. `build_mjcf` fills the parts, appends them in PARTS order and adds the object bodies.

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
import string
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Dict, List, Tuple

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
# lowest mocap height (env.grip_lo: fingertips 3 mm above the table, over the box's lower 47 mm).
GRIPPER_INIT = {"reach": (1.34, 0.75, 0.6), "push": (1.3629, 0.7491, TABLE_TOP + FINGER_HALF_LENGTH + 0.003),
                "declutter": (1.3, 0.75, 0.7)}
# Contact softness (default class): FetchPush's box and table use MuJoCo's defaults; the decluttering presets
# keep the stiffer contacts their stacks were tuned with.
CONTACT_SOL = {"push": ("0.02 1", "0.9 0.95 0.001")}
CONTACT_SOL_DEFAULT = ("0.01 1", "0.95 0.99 0.001")
ASSETS = Path(__file__).parent / "assets"  # the fixed parts of the MJCF, as templates
PARTS = ("scene.xml", "table.xml", "arm.xml")  # world and camera, table, arm with gripper and mocap: in body order
# The arm's hinge joints, base to wrist, as arm.xml declares them.
ARM_JOINTS = tuple(j.get("name") for j in ET.parse(ASSETS / "arm.xml").iter("joint") if j.get("type") == "hinge")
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
    lower = [(s, lvl, -1) for s in range(cfg.n_stacks) for lvl in range(cfg.stack_height - 1)]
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
    for s, lvl, a in ordered:
        if a >= 0:
            role = "behind"
        else:
            role = "free" if s < 0 else ("top" if lvl == cfg.stack_height - 1 else "lower")
        # Covered stacks are boxes (a sphere or capsule on a box rolls off a wide one and cannot cover it): the
        # bottom one flat, the one on it wider. Plain stacks (stack_cover = 0) have a box base and any top.
        if cfg.task == "push" or (s >= 0 and (lvl == 0 or cfg.stack_cover > 0)):
            shape = "box"
        else:
            shape = str(rng.choice(list(cfg.shapes)))
        out.append(Slot(shape=shape, role=role, stack=s, level=lvl, anchor=a))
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


def _vec(values) -> str:
    """An MJCF vector attribute: the values as Python prints them, space-separated."""
    return " ".join(map(str, values))


def _template_values(cfg: EnvConfig) -> Dict[str, object]:
    """What the placeholders of the asset templates stand for: this module's constants and `cfg`'s settings."""
    solref, solimp = CONTACT_SOL.get(cfg.task, CONTACT_SOL_DEFAULT)
    return dict(
        task=cfg.task, preset=cfg.preset, timestep=cfg.timestep, iterations=cfg.solver_iterations,
        ls_iterations=cfg.ls_iterations, max_geom_pairs=cfg.max_geom_pairs,
        max_contact_points=cfg.max_contact_points, solref=solref, solimp=solimp,
        camera_pos=" ".join(f"{v:.4f}" for v in camera_pos()), camera_fovy=CAMERA_FOVY,
        table_xy=_vec(TABLE_POS), table_top=TABLE_TOP, table_half=_vec(TABLE_HALF),
        # The table's visual box stops 1 mm under the collision plane of its top.
        table_body_z=TABLE_TOP / 2 - 0.001, table_body_half_height=TABLE_TOP / 2,
        base_xy=_vec(BASE_POS), shoulder_z=SHOULDER_Z, pedestal_half_height=SHOULDER_Z / 2,
        upper_arm=UPPER_ARM, forearm=FOREARM, wrist_to_grip=WRIST_TO_GRIP,
        wrist_capsule=WRIST_TO_GRIP - 0.085,  # the wrist link's capsule ends 85 mm short of the grip point
        finger_range=_vec(FINGER_RANGE), grip_down_quat=_vec(GRIP_DOWN_QUAT),
        gripper_init=_vec(GRIPPER_INIT[cfg.task]))


def _load_part(name: str, values: Dict[str, object], assets: Path = ASSETS) -> ET.Element:
    """The asset file `name` with its ${...} placeholders filled from `values` (a missing one raises KeyError)."""
    return ET.fromstring(string.Template((assets / name).read_text()).substitute(values))


def build_mjcf(cfg: EnvConfig, assets: Path = ASSETS) -> str:
    """The MJCF string of the scene for `cfg` (objects parked; `env.reset` places them).

    The fixed parts are the files PARTS in `assets` (the package's assets/ unless a test passes an edited
    copy), filled from this module's constants; the object bodies follow them.
    """
    values = _template_values(cfg)
    root, *parts = (_load_part(name, values, assets) for name in PARTS)
    for part in parts:
        root.extend(part)  # MuJoCo merges repeated top-level sections (asset, worldbody, ...) in document order
    objects = ET.SubElement(root, "worldbody")
    objects.extend(ET.fromstring(_object_xml(i, sl, cfg)) for i, sl in enumerate(slots(cfg)))
    ET.indent(root)
    return ET.tostring(root, encoding="unicode")
