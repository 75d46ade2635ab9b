"""Environment configuration: one frozen dataclass and the scene presets of thesis §7.2 / §7.3.

`EnvConfig` is data only. `validate()` runs on the host, once, before anything is traced, and raises a
`ValueError` with a one-line message; nothing inside jit checks user input.
"""
import dataclasses
import math
from typing import Optional, Tuple

TASKS = ("reach", "push", "declutter")
REWARDS = ("exp1", "exp2", "exp3", "exp4", "exp5", "exp6")
SHAPES = ("box", "sphere", "capsule")
IMPLS = ("auto", "jax", "warp")
RANDOMIZE = ("none", "light", "full")  # appearance randomisation levels (appearance.py)
GOAL_SIDES = ("gripper", "registered")


def option(default, help: str, **kw):  # pylint: disable=redefined-builtin (argparse's name for it)
    """A config dataclass field with its ``--help`` text, which cli.add_dataclass reads (every field needs one)."""
    return dataclasses.field(default=default, metadata={"help": help}, **kw)


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    task: str = option("declutter", "reach | push (FetchReach/FetchPush known-answer tasks) | declutter (thesis)")
    preset: str = option("single", "name of the preset this config came from (informational)")
    n_objects: int = option(3, "objects on the table (reach: 0, push: 1)")
    n_stacks: int = option(1, "number of stacks; each holds `stack_height` objects, the rest lie free")
    stack_height: int = option(2, "objects per stack, bottom to top")
    shapes: Tuple[str, ...] = option(SHAPES, "shapes drawn for free and behind objects; stacks are boxes")
    size_min: float = option(0.008, "bound: no object half-size (m, any "
                             "dimension) is smaller; the ranges below obey it")
    size_max: float = option(0.055, "bound: no object half-size is larger (<= 0.06, the gripper opening)")
    free_size: Tuple[float, float] = option((0.02, 0.035), "half-size range (m, per dimension) of free objects")
    base_size: Tuple[float, float] = option((0.012, 0.016), "half footprint range (m, x and y) of a stack's bottom box")
    base_half_height: Tuple[float, float] = option((0.013, 0.015), "half-height range (m) of a stack's bottom box")
    cover_half_height: Tuple[float, float] = option((0.015, 0.025), "half-height range (m) of the box on a "
                                                    "stack's bottom (level 1) and half-size range of boxes "
                                                    "above it; kept low so the light bottom box sinks < 1 mm")
    stack_cover: float = option(1.2, "level 1 overhangs the bottom box by stack_cover x its height on "
                                "every side, so the 45° camera cannot see under it (1.0 hides it exactly "
                                "at 45° elevation; far cells are seen at ~37°); 0: plain stacks, every "
                                "level drawn like a free object (box base, any shape above)")
    n_behind: int = option(0, "free objects hidden behind a stack: on the arm side, along the camera ray (<= n_stacks)")
    behind_size: Tuple[float, float] = option((0.015, 0.025), "half-size range (m, per dimension) of those objects")
    behind_gap: float = option(0.004, "horizontal gap between a stack and the object behind it (m)")
    density: float = option(400.0, "object density (kg/m^3); mass follows the per-episode size")
    randomize_size: bool = option(True, "draw object sizes per episode (else every range's midpoint)")
    randomize_color: bool = option(True, "draw object colours per episode (else a fixed palette)")
    randomize: str = option("none", "appearance randomisation drawn at reset, the same in both renderers "
                            "(appearance.py): none | light (light direction, intensity, ambient) | full (and "
                            "table/floor colours, camera jitter)")
    scene_seed: int = option(0, "seed of the compile-time shape assignment per object slot")
    spawn_half_extent: Tuple[float, float] = option((0.2, 0.28), "xy half extents of "
                                                    "the spawn area around table centre")
    cell_margin: float = option(0.003, "free space kept around the largest unit in a spawn-grid cell (m)")
    cell_jitter: float = option(0.01, "units move up to this far (m, per axis) "
                                "from their cell centre, within the margin")
    n_registered: int = option(3, "registered objects (thesis §4.2): positions observed; ids 0..n_registered-1")
    n_registered_occluded: int = option(2, "of those, how many are lower objects of stacks (occluded); rest unoccluded")
    reward: str = option("exp6", "declutter reward function, thesis Table 7.1")
    obs_goal: int = option(3, "declutter observation/goal structure, thesis Table 7.2")
    goal_side: str = option("gripper", "achieved goal holds the gripper (HER "
                            "relabels reach targets) | registered (Table 7.2)")
    near_threshold: float = option(0.1, '"distance to registered object < 0.1" (thesis Table 7.1), m')
    off_table_penalty: float = option(5.0, "declutter: reward -this per object that leaves the table "
                                      "(parked out of view) at that step; 5 is one contour at exp6's scale, "
                                      "0 turns it off (docs/design.md, \"Objects that leave the table\")")
    ray_count: int = option(0, 'declutter: > 0, the env counts the objects the scene camera sees '
                            '(raycount.py, a grid of this many ray rows) at reset and after every step, as '
                            'its contour count: a dense ground-truth oracle that the perception loop does not '
                            'overwrite (docs/perception.md, "Ray-cast count"); 0: counts come from perception')
    obs_time: bool = option(False, "append the episode's elapsed fraction t / episode_length to "
                            "the observation: the episode has a fixed horizon, so without it the "
                            "state is not Markov (docs/design.md, \"Time in the observation\")")
    distance_threshold: float = option(0.05, "reach/push success radius (Fetch), m")
    target_range: float = option(0.15, "reach/push goal offset range around the initial gripper (Fetch), m")
    obj_range: float = option(0.15, "push object offset range around the initial gripper (Fetch), m")
    min_obj_gripper_dist: float = option(0.1, "push: object starts at least this far from the gripper (Fetch), m")
    timestep: float = option(0.005, 'physics timestep (s); see docs/design.md "Physics setting"')
    substeps: int = option(8, "physics steps per control step (control period = timestep * substeps)")
    solver_iterations: int = option(8, "Newton solver iterations per physics step")
    ls_iterations: int = option(8, "line-search iterations per solver iteration")
    max_geom_pairs: int = option(-1, "MJX broad-phase cap on candidate pairs per collision-function group (-1: all)")
    max_contact_points: int = option(-1, "MJX cap on emitted contacts per condim group (-1: all)")
    episode_length: int = option(50, "control steps per episode (thesis §7.1)")
    action_scale: float = option(0.05, "metres of mocap motion per unit action (Fetch)")
    impl: str = option("auto", "MJX backend: auto (warp when warp-lang is installed and JAX sees a CUDA GPU, "
                       "else jax; jax for --seeds > 1) | jax | warp (MuJoCo Warp, the [warp] or [cuda] extra)")
    nconmax: Optional[int] = option(None, "warp: contact slots per env; x num_envs "
                                    "= MJX's naconmax (None: sized from scene)")
    njmax: Optional[int] = option(None, "warp: constraint rows per env (None: sized from the scene, config.budget)")

    @property
    def control_dt(self) -> float:
        return self.timestep * self.substeps

    def validate(self) -> "EnvConfig":
        """Host-side check of user input; raises ValueError with a one-line message. Returns self."""
        check_finite(self)
        _check(self.task in TASKS, f"task must be one of {TASKS}, got {self.task!r}")
        _check(self.reward in REWARDS, f"reward must be one of {REWARDS}, got {self.reward!r}")
        _check(self.obs_goal in (1, 2, 3), f"obs_goal must be 1, 2 or 3, got {self.obs_goal!r}")
        _check(self.goal_side in GOAL_SIDES, f"goal_side must be one of {GOAL_SIDES}, got {self.goal_side!r}")
        _check(self.impl in IMPLS, f"impl must be one of {IMPLS}, got {self.impl!r}")
        _check(self.randomize in RANDOMIZE, f"randomize must be one of {RANDOMIZE}, got {self.randomize!r}")
        _check(self.off_table_penalty >= 0, f"off_table_penalty must be >= 0, got {self.off_table_penalty}")
        _check(self.ray_count == 0 or (self.ray_count >= 3 and self.task == "declutter"),
               f"ray_count must be 0 or >= 3 ray rows (task declutter), got {self.ray_count} (task {self.task!r})")
        _check(self.impl != "warp" or warp_installed(),
               "impl 'warp' needs warp-lang: pip install 'mjx-declutter[warp]' (or use --impl jax)")
        for name in ("nconmax", "njmax"):
            value = getattr(self, name)
            _check(value is None or value >= 1, f"{name} must be >= 1 (or None: sized from the scene), got {value}")
        _check(len(self.shapes) > 0 and all(s in SHAPES for s in self.shapes),
               f"shapes must be a non-empty subset of {SHAPES}, got {self.shapes!r}")
        _check(self.n_objects >= 0, f"n_objects must be >= 0, got {self.n_objects}")
        _check(self.n_stacks >= 0, f"n_stacks must be >= 0, got {self.n_stacks}")
        _check(self.stack_height >= 2, f"stack_height must be >= 2, got {self.stack_height}")
        _check(self.n_stacks * self.stack_height <= self.n_objects,
               f"n_stacks * stack_height ({self.n_stacks * self.stack_height}) exceeds n_objects ({self.n_objects})")
        _check(0 < self.size_min <= self.size_max,
               f"need 0 < size_min <= size_max, got {self.size_min}, {self.size_max}")
        _check(self.size_max <= 0.06, f"size_max must be <= 0.06 m (gripper opening), got {self.size_max}")
        for name in ("free_size", "base_size", "base_half_height", "cover_half_height", "behind_size"):
            lo, hi = getattr(self, name)
            _check(self.size_min <= lo <= hi <= self.size_max,
                   f"{name} must satisfy size_min <= lo <= hi <= size_max ({self.size_min}, {self.size_max}), "
                   f"got {(lo, hi)}")
        cover = self.base_size[1] + 2 * self.stack_cover * self.base_half_height[1]
        _check(self.stack_cover >= 0 and cover <= self.size_max,
               f"need stack_cover >= 0 and base_size[1] + 2 * stack_cover * base_half_height[1] ({cover:.4f}) "
               f"<= size_max ({self.size_max})")
        _check(self.behind_gap >= 0 and self.cell_margin >= 0 and self.cell_jitter >= 0,
               f"behind_gap, cell_margin and cell_jitter must be >= 0, got {self.behind_gap}, {self.cell_margin}, "
               f"{self.cell_jitter}")
        _check(self.timestep > 0 and self.substeps >= 1,
               f"need timestep > 0 and substeps >= 1, got {self.timestep}, {self.substeps}")
        _check(self.episode_length >= 1, f"episode_length must be >= 1, got {self.episode_length}")
        _check(self.action_scale > 0, f"action_scale must be > 0, got {self.action_scale}")
        for name in ("density", "near_threshold", "distance_threshold"):
            _check(getattr(self, name) > 0, f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("target_range", "obj_range", "min_obj_gripper_dist"):
            _check(getattr(self, name) >= 0, f"{name} must be >= 0, got {getattr(self, name)}")
        _check(min(self.spawn_half_extent) > 0, f"spawn_half_extent must be > 0, got {self.spawn_half_extent}")
        _check(self.solver_iterations >= 1 and self.ls_iterations >= 1,
               f"solver_iterations and ls_iterations must be >= 1, got {self.solver_iterations}, {self.ls_iterations}")
        if self.task == "reach":
            _check(self.n_objects == 0, f"task 'reach' needs n_objects == 0, got {self.n_objects}")
        elif self.task == "push":
            _check(self.n_objects == 1 and self.n_stacks == 0,
                   f"task 'push' needs n_objects == 1 and n_stacks == 0, got {self.n_objects}, {self.n_stacks}")
        else:
            _check(self.n_objects >= 1, f"task 'declutter' needs n_objects >= 1, got {self.n_objects}")
            _check(1 <= self.n_registered <= self.n_objects,
                   f"n_registered must be in [1, n_objects={self.n_objects}], got {self.n_registered}")
            _check(0 <= self.n_registered_occluded <= self.n_registered,
                   f"n_registered_occluded must be in [0, n_registered={self.n_registered}], "
                   f"got {self.n_registered_occluded}")
            n_free = self.n_objects - self.n_stacks * self.stack_height
            _check(0 <= self.n_behind <= min(self.n_stacks, n_free),
                   f"n_behind must be in [0, min(n_stacks, free objects)] = [0, {min(self.n_stacks, n_free)}], "
                   f"got {self.n_behind}")
            n_lower = self.n_stacks * (self.stack_height - 1)
            _check(self.n_registered_occluded <= n_lower,
                   f"n_registered_occluded ({self.n_registered_occluded}) exceeds the stacked lower objects "
                   f"({n_lower})")
        return self


# Warp budgets (docs/design.md, "Warp backend"; bench/contact_budget.py measures them). The peak ncon / nefc of
# any physics step over 200 random episodes per preset in MuJoCo C lie under base + per_object * n_objects
# (reach 0/7, push 14/63, single 25/108, multi 56/231, dense 127/515); the budget is that line x BUDGET_MARGIN.
CONTACTS_BASE, CONTACTS_PER_OBJECT = 16, 4
ROWS_BASE, ROWS_PER_OBJECT = 64, 16
BUDGET_MARGIN = 1.5


def warp_installed() -> bool:
    """MJX's Warp backend can run: warp-lang imports, and with it MJX's bundled MuJoCo Warp."""
    from mujoco.mjx import warp as mjx_warp  # pylint: disable=import-outside-toplevel (mjx imports it anyway)
    return bool(mjx_warp.WARP_INSTALLED) and mjx_warp.mujoco_warp is not None


def budget(cfg: EnvConfig) -> Tuple[int, int]:
    """(nconmax, njmax) per env for the Warp backend: the config's values, else sized from the scene."""
    def size(base, per_object):  # rounded up to a multiple of 8
        return 8 * math.ceil(BUDGET_MARGIN * (base + per_object * cfg.n_objects) / 8)
    return (cfg.nconmax or size(CONTACTS_BASE, CONTACTS_PER_OBJECT), cfg.njmax or size(ROWS_BASE, ROWS_PER_OBJECT))


def _check(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(message)


def check_finite(cfg) -> None:
    """ValueError naming the first float field of the config dataclass ``cfg`` (alone or in a tuple) that is NaN
    or infinite. Each config's validate() runs it first: a range check such as ``x < 0`` reads NaN as in range."""
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        values = value if isinstance(value, tuple) else (value,)
        if any(isinstance(v, float) and not math.isfinite(v) for v in values):
            raise ValueError(f"{f.name} must be finite, got {value}")


_PRESETS = {
    # thesis §7.2: three objects, a stack of two plus one free; all three registered. The plain layout
    # (docs/design.md, "Placement and occlusion"): the physics tests' reference scene.
    "single": dict(n_objects=3, n_stacks=1, stack_height=2, n_registered=3, n_registered_occluded=1,
                   stack_cover=0.0, cell_jitter=0.003),
    # thesis §7.3: several stacks and clusters; one free object hides behind each stack.
    "multi": dict(n_objects=12, n_stacks=3, stack_height=2, n_registered=3, n_registered_occluded=2,
                  n_behind=3, spawn_half_extent=(0.23, 0.31), max_geom_pairs=24, max_contact_points=96),
    "dense": dict(n_objects=30, n_stacks=6, stack_height=3, n_registered=3, n_registered_occluded=2,
                  n_behind=6, size_min=0.006, size_max=0.04, free_size=(0.018, 0.028),
                  behind_size=(0.014, 0.02), base_size=(0.012, 0.016), base_half_height=(0.006, 0.008),
                  cover_half_height=(0.01, 0.016),
                  spawn_half_extent=(0.23, 0.33), max_geom_pairs=48, max_contact_points=160),
    # known-answer tasks: FetchReach / FetchPush semantics with the same arm.
    "reach": dict(task="reach", n_objects=0, n_stacks=0, n_registered=0, n_registered_occluded=0),
    # FetchPush's object is a 5 cm cube of 2 kg: density 16000 (the 400 of the table objects makes it 50 g,
    # which the mocap-driven gripper flicks instead of pushing).
    "push": dict(task="push", n_objects=1, n_stacks=0, n_registered=1, n_registered_occluded=0,
                 shapes=("box",), free_size=(0.025, 0.025), randomize_size=False, density=16000.0),
}
PRESETS = tuple(_PRESETS)


def preset(name: str, **overrides) -> EnvConfig:
    """The named preset (`single`, `multi`, `dense`, `reach`, `push`) with field overrides, validated."""
    if name not in _PRESETS:
        raise ValueError(f"preset must be one of {PRESETS}, got {name!r}")
    fields = {f.name for f in dataclasses.fields(EnvConfig)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"unknown EnvConfig field(s): {', '.join(unknown)}")
    return EnvConfig(**{"preset": name, **_PRESETS[name], **overrides}).validate()
