"""The MJX environments of thesis §5 / §7.2-7.3: decluttering, plus the FetchReach / FetchPush known-answer tasks.

`GoalEnv` is the contract every task keeps (docs/design.md, "The environment contract"). `FetchEnv` holds what
the tasks share: the Fetch-style arm on its mocap weld, the table objects and their physics, the health checks
and Fetch's sparse distance reward. `ReachEnv`, `PushEnv` and `DeclutterEnv` add their placement, observation
and reward; `make_env(cfg, num_envs)` returns the one cfg.task names.

The classes do every untraced thing (MJCF, `mjx.put_model`, id lookups, settling the arm onto the mocap with
MuJoCo C). `reset(key)` and `step(state, action)` are pure and unbatched; batch them with `jax.vmap` over
`num_envs` envs and auto-reset with `AutoReset`. See docs/design.md for the goal layout and the contour semantics.
"""
import abc
import contextlib
import io
from typing import Any, Dict, NamedTuple, Optional, Sequence, Tuple

import flax.struct
import jax
import jax.numpy as jnp
import mujoco
import numpy as np

with contextlib.redirect_stdout(io.StringIO()):  # MJX prints "Failed to import warp" when warp-lang is absent
    from mujoco import mjx

from mjx_declutter import appearance, config, raycount, scene, variants
from mjx_declutter.appearance import hsv_to_rgb, quat_mul
from mjx_declutter.config import EnvConfig

# Reward scales per thesis Table 7.1 over the raw terms of `DeclutterEnv.compute_terms`.
REWARD_SCALES = {
    "exp1": {"contours_vs_prev": 1.0},
    "exp2": {"contours_vs_prev": 1.0, "near_registered": 1.0},
    "exp3": {"contours_vs_start": 1.0, "near_registered": 5.0},
    "exp4": {"contours_vs_prev": 1.0, "near_registered": 10.0},
    "exp5": {"contours_vs_start": 0.5, "near_registered": 0.2, "increase": 0.3},
    "exp6": {"contours_vs_start": 5.0, "near_registered": 10.0, "increase": 15.0},
}
REWARD_TERMS = ("contours_vs_prev", "contours_vs_start", "near_registered", "increase")
OFF_TABLE_TERM = "off_table"  # objects that left the table at the step; scaled by -cfg.off_table_penalty
CONTOUR_KEYS = ("contours", "contours_prev", "contours_start", "contours_max", "contours_measured")
WORKSPACE_MARGIN = 0.02  # an object centre this far beyond the table top's edge is out of the workspace
FAR = 1e6
# MuJoCo Warp's overflow bits (mujoco_warp OverflowType) that mean a budget was too small and contacts or
# constraint rows were dropped: NEFC, NJMAX_NNZ, BROADPHASE, NARROWPHASE, CCD, NVMAX. They stay set until reset.
WARP_BUDGET_BITS = (1 << 0) | (1 << 1) | (1 << 2) | (1 << 3) | (1 << 4) | (1 << 7)
# ITERATIONS and LS_ITERATIONS: the solver, or a line search, stopped at its iteration limit. Not budgets: the
# step is only less converged. `step` clears them before its substeps, so they count this step's.
WARP_SOLVER_LIMIT, WARP_LS_LIMIT = 1 << 9, 1 << 10
WARP_LIMIT_BITS = WARP_SOLVER_LIMIT | WARP_LS_LIMIT
WARP_FLAGS = ("overflow", "solver_limit", "ls_limit")  # the step metrics that overflow_flags fills


@flax.struct.dataclass
class State:
    data: mjx.Data
    obs: Dict[str, jax.Array]
    reward: jax.Array
    done: jax.Array
    metrics: Dict[str, jax.Array]
    info: Dict[str, Any]


class Ids(NamedTuple):
    """MuJoCo ids and addresses of the scene, looked up once on the host (numpy). Object i is body `obj{i}`;
    the first `n_registered` are the registered objects."""
    gripper: int  # body id of `gripper`, whose position is the grip point
    obj_body: np.ndarray  # (n_objects,) body ids of obj0..obj{n-1}
    obj_geom: np.ndarray  # (n_objects,) their geom ids (`obj{i}_geom`)
    obj_qpos: np.ndarray  # (n_objects,) qpos address of each free joint: position at +0..2, quaternion at +3..6
    obj_qvel: np.ndarray  # (n_objects,) dof address of each free joint: linear at +0..2, angular at +3..5
    obj_dofs: np.ndarray  # (n_objects, 6) the six dof addresses of each free joint
    arm_qpos: np.ndarray  # (7,) qpos addresses of scene.ARM_JOINTS
    finger_qpos: np.ndarray  # (2,) qpos addresses of the left and right finger slides
    finger_qvel: np.ndarray  # (2,) their dof addresses


def lookup_ids(m: mujoco.MjModel, n_objects: int) -> Ids:
    """Host: the `Ids` of a compiled scene with `n_objects` objects."""
    obj_body = np.array([m.body(f"obj{i}").id for i in range(n_objects)], np.int32)
    obj_qvel = np.array([m.jnt_dofadr[m.body_jntadr[b]] for b in obj_body], np.int32)
    fingers = [m.joint(j).id for j in ("left_finger", "right_finger")]
    return Ids(
        gripper=m.body("gripper").id, obj_body=obj_body,
        obj_geom=np.array([m.geom(f"obj{i}_geom").id for i in range(n_objects)], np.int32),
        obj_qpos=np.array([m.jnt_qposadr[m.body_jntadr[b]] for b in obj_body], np.int32), obj_qvel=obj_qvel,
        obj_dofs=(obj_qvel[:, None] + np.arange(6)).astype(np.int32),
        arm_qpos=np.array([m.jnt_qposadr[m.joint(j).id] for j in scene.ARM_JOINTS], np.int32),
        finger_qpos=np.array([m.jnt_qposadr[j] for j in fingers]),
        finger_qvel=np.array([m.jnt_dofadr[j] for j in fingers]))


class GoalEnv(abc.ABC):
    """The goal-env contract (docs/design.md, "The environment contract") that the learner and AutoReset use.

    `reset`/`step` are pure and unbatched over `State`; `compute_reward` and `is_success` are pure over
    (possibly relabelled) goals and broadcast over leading axes. `num_envs` is the batch that reset/step will be
    vmapped over: the env owns it because MuJoCo Warp sizes one contact buffer for the whole batch when the env
    is built.
    """
    obs_size: int
    goal_size: int
    action_size: int
    episode_length: int
    num_envs: int
    reward_terms: Tuple[str, ...] = ()  # raw reward terms (compute_terms), logged as metrics "reward/<term>"
    reward_info_keys: Tuple[str, ...] = ()  # the info keys compute_reward reads; a learner keeps them for HER
    reward_range: Optional[Tuple[float, float]] = None  # (lo, hi) of one step's reward, where exactly bounded

    @abc.abstractmethod
    def reset(self, key: jax.Array) -> State:
        """A fresh episode. Pure and unbatched."""

    @abc.abstractmethod
    def step(self, state: State, action: jax.Array) -> State:
        """One control step. Pure and unbatched."""

    @abc.abstractmethod
    def compute_reward(self, achieved_goal, desired_goal, info) -> jax.Array:
        """Pure reward for (possibly relabelled) goals; broadcasts over leading axes of goals and info."""

    @abc.abstractmethod
    def is_success(self, achieved_goal, desired_goal) -> jax.Array:
        """Pure success flag; broadcasts over leading axes."""

    @abc.abstractmethod
    def set_contours(self, state: State, counts: jax.Array) -> State:
        """Inject a measured contour count (pure, unbatched)."""

    def compute_terms(self, achieved_goal, desired_goal, info) -> Dict[str, jax.Array]:
        """The raw reward terms named in `reward_terms`, before scaling; broadcasts like compute_reward."""
        del achieved_goal, desired_goal, info
        return {}


def make_env(cfg: EnvConfig, num_envs: int = 1, run_cfgs: Sequence[EnvConfig] = ()) -> "FetchEnv":
    """The env of cfg.task (`ReachEnv`, `PushEnv` or `DeclutterEnv`), for `num_envs` vmapped envs.

    ``run_cfgs`` (one per run of a many-run program, each differing from ``cfg`` at most in
    variants.ENV_FIELDS): the reward each run's steps pay, read in the traced run (variants.py)."""
    tasks = {"reach": ReachEnv, "push": PushEnv, "declutter": DeclutterEnv}
    if cfg.task not in tasks:
        raise ValueError(f"task must be one of {tuple(tasks)}, got {cfg.task!r}")
    env = tasks[cfg.task](cfg, num_envs=num_envs)
    if run_cfgs:
        variants.check((cfg, *run_cfgs))
        env.run_cfgs = tuple(c.validate() for c in run_cfgs)
    return env


class FetchEnv(GoalEnv):
    """The Fetch-style arm on a table, shared by the tasks: a mocap weld moves the gripper by action[:3] x
    action_scale per control step, within `grip_lo`..`grip_hi`; objects are free bodies whose size, colour and
    mass each episode draws (`_sample_scene`). Reward and success are Fetch's: -1/0 by `distance_threshold`.

    A task class sets `task` and `n_registered` and implements `_place` (object poses and goal at reset) and
    `_task_obs` (its observation and goals).
    """
    task: str = ""  # the cfg.task this class serves
    n_registered = 0  # registered objects (thesis §4.2): the first ids, whose positions are observed
    action_size = 4
    reward_range = (-1.0, 0.0)  # Fetch's sparse reward: -1 until the goal is within distance_threshold
    ray_counter: Optional[raycount.RayCounter] = None  # the env's own visible-object count (DeclutterEnv)
    run_cfgs: Tuple[EnvConfig, ...] = ()  # a many-run program's configs, where their rewards differ (make_env)

    def __init__(self, cfg: EnvConfig, num_envs: int = 1):
        self.cfg = cfg.validate()
        if cfg.task != self.task:
            raise ValueError(f"{type(self).__name__} serves task {self.task!r}, not {cfg.task!r}: "
                             "build the env with make_env(cfg)")
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.impl = resolve_impl(cfg.impl)  # "jax" or "warp"; cfg.impl may say "auto"
        self.num_envs = num_envs
        self.nconmax, self.njmax = config.budget(cfg)
        self.slots = scene.slots(cfg)
        self.mjcf = scene.build_mjcf(cfg)
        self.mj_model = mujoco.MjModel.from_xml_string(self.mjcf)
        self.mx = mjx.put_model(self.mj_model, impl=self.impl)
        if self.impl == "warp":
            self.mx = _quiet_limits(self.mx)
        # XLA:CPU runs MJX's vmapped kinematics ~100x slower per env than one env at a time, so on a CPU the
        # JAX backend's physics maps over a vmapped batch instead (docs/design.md, "Batching on the CPU").
        mapped = self.impl == "jax" and jax.default_backend() == "cpu"
        self._physics = _sequential_under_vmap(self._substeps) if mapped else self._substeps
        self._kinematics = _sequential_under_vmap(mjx.kinematics) if mapped else mjx.kinematics
        # Warp's make_data takes the MjModel and the budgets; build it once and copy it in reset.
        self._data0 = None if self.impl == "jax" else mjx.make_data(
            self.mj_model, impl="warp", naconmax=self.nconmax * num_envs, njmax=self.njmax)
        self.n_objects = cfg.n_objects
        self.episode_length = cfg.episode_length
        self.ids = lookup_ids(self.mj_model, self.n_objects)
        self._subtreemass0 = self.mj_model.body_subtreemass.copy()  # compiled values; write_mujoco may edit mj_model
        self._shape = np.array([["box", "sphere", "capsule"].index(s.shape) for s in self.slots], np.int32)
        self._size_ids()
        self._grip_init = np.array(scene.GRIPPER_INIT[cfg.task], np.float32)
        # The mocap target's box: the table top + 0.1 m around, fingertips 3 mm above the table up to 0.6 m over it.
        self.grip_lo = np.array([scene.TABLE_POS[0] - scene.TABLE_HALF[0] - 0.1,
                                 scene.TABLE_POS[1] - scene.TABLE_HALF[1] - 0.1,
                                 scene.TABLE_TOP + scene.FINGER_HALF_LENGTH + 0.003], np.float32)
        self.grip_hi = np.array([scene.TABLE_POS[0] + scene.TABLE_HALF[0] + 0.1,
                                 scene.TABLE_POS[1] + scene.TABLE_HALF[1] + 0.1, scene.TABLE_TOP + 0.6], np.float32)
        self._qpos0 = self._settled_qpos()
        # the randomised look of each episode (none: the asset files'); only the renderers read it
        self.look = None if cfg.randomize == "none" else appearance.Look(self.mj_model, cfg.randomize)
        obs_size, self.goal_size = self._sizes()
        self.obs_size = obs_size + int(cfg.obs_time)

    # ---------------------------------------------------------------- task hooks
    @abc.abstractmethod
    def _sizes(self) -> Tuple[int, int]:
        """(observation size without the time feature, goal size)."""

    @abc.abstractmethod
    def _place(self, keys, size: jax.Array, grip0: jax.Array):
        """(object positions (n, 3) or None, quaternions (n, 4) or None, goal (3,)) of a fresh episode, from
        keys (placement, goal, object) and the episode's object sizes."""

    @abc.abstractmethod
    def _task_obs(self, data: mjx.Data, info: Dict[str, Any], arm) -> Tuple[jax.Array, jax.Array, jax.Array]:
        """(observation, achieved goal, desired goal) before the time feature; arm = (grip position, its
        displacement over the last control step, finger positions, finger velocities x dt)."""

    def _grip_command(self, action):
        """The finger command in [-1, 1]: Fetch blocks the gripper for reach and push."""
        del action
        return 0.0

    def _left_table(self, model, data, parked, left, size):
        """(data, parked, ends) for the objects that left the table at this step (`left`): Fetch ends the episode
        as a blowup (parked positions would become HER goals no push can reach)."""
        del model, size
        return data, parked, left.any()

    def _measure(self, model: mjx.Model, data: mjx.Data, info: Dict[str, Any]) -> Dict[str, Any]:
        """info after a look at the scene: a task without its own count leaves it unmeasured."""
        del model, data
        return info

    # ---------------------------------------------------------------- setup (host)
    def _settled_qpos(self) -> np.ndarray:
        """Arm joint angles holding the gripper at its start pose: 1 s of MuJoCo C from an elbow-up guess."""
        m, d = self.mj_model, mujoco.MjData(self.mj_model)
        d.qpos[self.ids.arm_qpos] = scene.ARM_QPOS_GUESS
        d.mocap_pos[0] = self._grip_init
        for i, q in zip(self.ids.obj_qpos, range(self.n_objects)):
            d.qpos[i:i + 3] = (3.0 + 0.2 * q, 0.0, 0.1)  # parked, out of the way
        for _ in range(int(1.0 / m.opt.timestep)):
            mujoco.mj_step(m, d)
        return d.qpos.copy()

    def _size_ids(self) -> None:
        """Host lookups for the per-episode sizes: each slot's draw range, and which box a stack cover covers."""
        cfg, sl = self.cfg, self.slots
        rng = [scene.draw_range(cfg, x) for x in sl]
        self._size_lo = np.array([r[0] for r in rng], np.float32).reshape(-1, 3)
        self._size_hi = np.array([r[1] for r in rng], np.float32).reshape(-1, 3)
        self._is_cover = np.array([scene.size_kind(cfg, x) == "cover" for x in sl], bool)
        bases = {x.stack: i for i, x in enumerate(sl) if x.stack >= 0 and x.level == 0}
        self._base_of = np.array([bases.get(x.stack, 0) for x in sl], np.int32)

    # ---------------------------------------------------------------- per-episode scene
    def _sample_scene(self, key: jax.Array) -> Dict[str, jax.Array]:
        """Per-object size, rgba, mass and diagonal inertia for one episode (scene randomisation).

        Each slot draws from its role's range (scene.draw_range). A stack's level-1 box covers the flat bottom
        box: its half footprint is the bottom's plus stack_cover x the bottom's height.
        """
        cfg, n = self.cfg, self.n_objects
        k_size, k_col = jax.random.split(key)
        if cfg.randomize_size:
            u = jax.random.uniform(k_size, (n, 3))
        else:
            u = jnp.full((n, 3), 0.5)
        raw = jnp.asarray(self._size_lo) + u * jnp.asarray(self._size_hi - self._size_lo)
        shape = jnp.asarray(self._shape)[:, None]
        # box: half extents; sphere: radius; capsule: 0.75 * (radius, half-length) so footprints fit a cell.
        size = jnp.where(shape == 0, raw, jnp.where(shape == 1, raw[:, :1] * jnp.array([1.0, 0.0, 0.0]),
                                                    0.75 * raw * jnp.array([1.0, 1.0, 0.0])))
        if self._is_cover.any():
            base = size[self._base_of]
            cover = jnp.concatenate([base[:, :2] + 2 * cfg.stack_cover * base[:, 2:], raw[:, 2:]], -1)
            size = jnp.where(jnp.asarray(self._is_cover)[:, None], cover, size)
        mass, inertia = _mass_inertia(self._shape, size, cfg.density)
        if cfg.randomize_color:
            hsv = jax.random.uniform(k_col, (n, 3), minval=jnp.array([0.0, 0.5, 0.5]), maxval=1.0)
            rgb = hsv_to_rgb(hsv)
        else:
            rgb = jnp.asarray(_PALETTE)[jnp.arange(n) % len(_PALETTE)]
        rgba = jnp.concatenate([rgb, jnp.ones((n, 1))], -1)
        return {"size": size, "rgba": rgba, "mass": mass, "inertia": inertia}

    def episode_model(self, scene_params: Dict[str, jax.Array]) -> mjx.Model:
        """The MJX model of one episode: `mx` with the object fields of `scene_params` (state.info["scene"];
        batched under vmap). Physics, kinematics and ray casts of that episode run on it."""
        if self.n_objects == 0:
            return self.mx
        g, b, v = self.ids.obj_geom, self.ids.obj_body, self.ids.obj_dofs
        body_iw, dof_iw = _invweight(scene_params["mass"], scene_params["inertia"])
        return self.mx.tree_replace({
            "geom_size": self.mx.geom_size.at[g].set(scene_params["size"]),
            "geom_rgba": self.mx.geom_rgba.at[g].set(scene_params["rgba"]),
            "body_mass": self.mx.body_mass.at[b].set(scene_params["mass"]),
            "body_inertia": self.mx.body_inertia.at[b].set(scene_params["inertia"]),
            # Constraint regularisation scales with these; stale compiled values make contacts explode.
            "body_invweight0": self.mx.body_invweight0.at[b].set(body_iw),
            "dof_invweight0": self.mx.dof_invweight0.at[v].set(dof_iw),
            "dof_M0": self.mx.dof_M0.at[v].set(_dof_m0(scene_params["mass"], scene_params["inertia"])),
            "body_subtreemass": self._subtreemass(scene_params["mass"]),
        })

    def _subtreemass(self, mass, xp=jnp):
        """body_subtreemass with new object masses (objects are children of the world body)."""
        base, b = self._subtreemass0, self.ids.obj_body
        delta = mass.sum() - base[b].sum()
        if xp is jnp:
            return jnp.asarray(base).at[b].set(mass).at[0].add(delta)
        out = base.copy()
        out[b] = mass
        out[0] += delta
        return out

    def half_height(self, size: jax.Array) -> jax.Array:
        """Vertical half extent of each object at rest (boxes upright, capsules lying), from its scene size."""
        return jnp.where(jnp.asarray(self._shape) == 0, size[:, 2], size[:, 0])

    # ---------------------------------------------------------------- reset / step
    def reset(self, key: jax.Array) -> State:
        """A fresh episode. Pure and unbatched."""
        k_rng, k_scene, k_place, k_goal, k_obj = jax.random.split(key, 5)
        scene_params = self._sample_scene(k_scene)
        data = mjx.make_data(self.mx, impl="jax") if self._data0 is None else self._data0
        ftype = data.qpos.dtype  # float32 unless jax_enable_x64
        qpos = jnp.asarray(self._qpos0, ftype)
        grip0 = jnp.asarray(self._grip_init, ftype)
        pos, quat, goal = self._place((k_place, k_goal, k_obj), scene_params["size"], grip0)
        if self.n_objects:
            adr = jnp.asarray(self.ids.obj_qpos)[:, None]
            qpos = qpos.at[adr + jnp.arange(3)].set(pos).at[adr + 3 + jnp.arange(4)].set(quat)
        data = data.replace(qpos=qpos.astype(ftype), mocap_pos=grip0[None], ctrl=jnp.zeros(self.mj_model.nu, ftype))
        # Kinematics is all the observation needs; mjx.step runs the full forward pass before integrating.
        model = self.episode_model(scene_params)
        data = self._kinematics(model, data)
        zero, no = jnp.zeros(()), jnp.zeros((), bool)
        info = {
            "rng": k_rng, "t": jnp.zeros((), jnp.int32), "goal": goal, "scene": scene_params,
            "prev_grip": data.xpos[self.ids.gripper], "blowup": no, "overflow": no, "truncated": no,
            "contours": zero, "contours_prev": zero, "contours_start": zero, "contours_max": zero,
            "contours_measured": no, "parked": jnp.zeros(self.n_objects, bool), "off_table": zero,
        }
        if self.look is not None:  # its own stream: a key's scene is the same at every level
            info["look"] = self.look.sample(jax.random.fold_in(key, appearance.SALT))
        info = self._measure(model, data, info)  # the starting count of the episode, where the env counts
        obs = self._obs(data, info)
        metrics = {"blowup": zero, "off_table": zero, "is_success": zero, "reward": zero,
                   **{k: zero for k in WARP_FLAGS}, **{f"reward/{k}": zero for k in self.reward_terms}}
        return State(data=data, obs=obs, reward=zero, done=jnp.zeros(()), metrics=metrics, info=info)

    def step(self, state: State, action: jax.Array) -> State:
        """One control step: move the mocap by action[:3] * action_scale, command the fingers, substep."""
        self._check_action(action)
        finite = jnp.isfinite(action).all()  # under jit a NaN/inf action cannot raise: it ends the episode as a blowup
        action = jnp.where(finite, jnp.clip(action, -1.0, 1.0), 0.0)
        grip = state.data.xpos[self.ids.gripper]
        model = self.episode_model(state.info["scene"])
        data = self._physics(model, self._actuate(state.data, grip, action))

        finite_state, out = self._health(data)  # before parking, which would overwrite a parked object's NaN
        left = out & ~state.info["parked"]  # objects that left the table at this step (parked ones stay outside it)
        data, parked, ends = self._left_table(model, data, state.info["parked"], left, state.info["scene"]["size"])
        physical = ~finite_state | ends | ~finite
        off_table = jnp.where(finite_state, left.sum(), 0).astype(jnp.float32)
        flags = self.warp_flags(data)
        # A budget overflow dropped contacts or rows: the physics is wrong, so it ends the episode like a blow-up
        # and keeps the episode out of the replay buffer (info["blowup"] is what the learner reads).
        blowup = physical | flags["overflow"]
        t = state.info["t"] + 1
        truncated = t >= self.cfg.episode_length
        info = {**state.info, "t": t, "blowup": blowup, "overflow": flags["overflow"], "truncated": truncated,
                "prev_grip": grip, "parked": parked, "off_table": off_table}
        info = self._measure(model, data, info)  # poses one substep behind qpos, as mjx.step leaves them
        obs = self._obs(data, info)
        reward, terms = self._reward_and_terms(obs["achieved_goal"], obs["desired_goal"], info)
        success = self.is_success(obs["achieved_goal"], obs["desired_goal"])
        reward = jnp.where(blowup, 0.0, reward)
        done = (truncated | blowup).astype(jnp.float32)
        # off_table counts the objects that left the table top at this step, in a finite state (push: its blowups).
        metrics = {"blowup": physical.astype(jnp.float32), "off_table": off_table,
                   **{k: v.astype(jnp.float32) for k, v in flags.items()},
                   "is_success": success.astype(jnp.float32), "reward": reward,
                   **{f"reward/{k}": v for k, v in terms.items()}}
        return State(data=data, obs=obs, reward=reward, done=done, metrics=metrics, info=info)

    def _actuate(self, data: mjx.Data, grip: jax.Array, action: jax.Array) -> mjx.Data:
        """data with the mocap target and finger command of a clipped, finite action (Warp: this step's
        iteration-limit bits cleared)."""
        # Fetch re-anchors the mocap on the gripper each step, so the command never winds up.
        target = jnp.clip(grip + action[:3] * self.cfg.action_scale, self.grip_lo, self.grip_hi)
        fingers = data.qpos[self.ids.finger_qpos]
        ctrl = jnp.clip(fingers + self._grip_command(action) * 0.05, *scene.FINGER_RANGE)
        data = data.replace(mocap_pos=target[None].astype(data.mocap_pos.dtype), ctrl=ctrl.astype(data.ctrl.dtype))
        if self.impl != "warp":
            return data
        bits = data._impl.overflow  # pylint: disable=protected-access (MuJoCo Warp's per-env overflow bitfield)
        return data.replace(_impl=data._impl.replace(overflow=clear_limits(bits)))  # pylint: disable=protected-access

    def _substeps(self, model: mjx.Model, data: mjx.Data) -> mjx.Data:
        return jax.lax.fori_loop(0, self.cfg.substeps, lambda _, d: mjx.step(model, d), data)

    def _check_action(self, action) -> None:
        """Host-side check of an action given through the API: its shape always, its values when concrete.

        Under jit or vmap the values are traced and cannot raise; `step` then treats a non-finite action as a blowup.
        """
        shape = action.shape if hasattr(action, "shape") else np.shape(action)
        if shape != (self.action_size,):
            raise ValueError(f"action must have shape ({self.action_size},), got {shape}")
        if not isinstance(action, jax.core.Tracer) and not np.isfinite(np.asarray(action, np.float64)).all():
            raise ValueError(f"action must be finite, got {np.asarray(action).tolist()}")

    def warp_flags(self, data: mjx.Data) -> Dict[str, jax.Array]:
        """Bool flags of `WARP_FLAGS` for one env's data: a Warp budget overflowed in this episode (sticky until
        reset), the solver or a line search hit its iteration limit in this step. Always false under JAX."""
        if self.impl != "warp":
            return {k: jnp.zeros((), bool) for k in WARP_FLAGS}
        return overflow_flags(data._impl.overflow)  # pylint: disable=protected-access

    def _health(self, data: mjx.Data) -> Tuple[jax.Array, jax.Array]:
        """(finite: qpos, qvel and object positions are finite; out (n_objects,): the object's centre is outside
        the table top (+ margin) or its height band, pushed off or launched; false where it is not finite)."""
        finite = jnp.isfinite(data.qpos).all() & jnp.isfinite(data.qvel).all()
        p = data.xpos[self.ids.obj_body]
        half = jnp.asarray(scene.TABLE_HALF) + WORKSPACE_MARGIN
        out_xy = (jnp.abs(p[:, :2] - jnp.asarray(scene.TABLE_POS)) > half).any(-1)
        out_z = (p[:, 2] < scene.TABLE_TOP - 0.05) | (p[:, 2] > scene.TABLE_TOP + 1.0)
        return finite & jnp.isfinite(p).all(), out_xy | out_z

    # ---------------------------------------------------------------- observations, rewards, contours
    def _obs(self, data: mjx.Data, info: Dict[str, Any]) -> Dict[str, jax.Array]:
        """Goal-env observation dict. Velocities are per control step (Fetch multiplies by dt)."""
        cfg, dt = self.cfg, self.cfg.control_dt
        grip = data.xpos[self.ids.gripper]
        grip_velp = grip - info["prev_grip"]  # displacement over the last control step = velp * dt
        arm = (grip, grip_velp, data.qpos[self.ids.finger_qpos], data.qvel[self.ids.finger_qvel] * dt)
        obs, ag, dg = self._task_obs(data, info, arm)
        if cfg.obs_time:
            obs = jnp.concatenate([obs, (info["t"] / cfg.episode_length)[None].astype(obs.dtype)])
        clean = lambda x: jnp.nan_to_num(x, nan=0.0, posinf=FAR, neginf=-FAR).astype(jnp.float32)
        return {"observation": clean(obs), "achieved_goal": clean(ag), "desired_goal": clean(dg)}

    def _reward_and_terms(self, achieved_goal, desired_goal, info):
        """(reward, raw terms): Fetch's -(distance > distance_threshold), with no terms."""
        del info
        d = jnp.linalg.norm(achieved_goal - desired_goal, axis=-1)
        return -(d > self.cfg.distance_threshold).astype(jnp.float32), {}

    def compute_reward(self, achieved_goal, desired_goal, info) -> jax.Array:
        """Pure reward for (possibly relabelled) goals; broadcasts over leading axes of goals and info."""
        return self._reward_and_terms(achieved_goal, desired_goal, info)[0]

    def is_success(self, achieved_goal, desired_goal) -> jax.Array:
        """Fetch: the achieved goal within distance_threshold (0.05 m) of the desired one."""
        return jnp.linalg.norm(achieved_goal - desired_goal, axis=-1) < self.cfg.distance_threshold

    def set_contours(self, state: State, counts: jax.Array) -> State:
        """Inject a measured contour count (pure, unbatched; vmap for a batch).

        The first measurement after reset sets current, previous, starting and max to `counts`; later ones
        shift current into previous and raise max. The observation is refreshed; the reward is not.
        """
        info = _with_count(state.info, counts)
        return state.replace(info=info, obs=self._obs(state.data, info))

    # ---------------------------------------------------------------- host helpers
    def write_mujoco(self, state_i: State, mj_model: mujoco.MjModel, mj_data: mujoco.MjData) -> None:
        """Host: copy ONE env's state (qpos, qvel, mocap, ctrl, object size/rgba/mass/inertia, look) into MuJoCo C.

        NOT a pure jittable method. Also refreshes geom_rbound/geom_aabb so MuJoCo C's broad phase matches.
        """
        d = state_i.data
        mj_data.qpos[:] = np.asarray(d.qpos)
        mj_data.qvel[:] = np.asarray(d.qvel)
        mj_data.act[:] = np.asarray(d.act)
        mj_data.ctrl[:] = np.asarray(d.ctrl)
        mj_data.mocap_pos[:] = np.asarray(d.mocap_pos)
        mj_data.mocap_quat[:] = np.asarray(d.mocap_quat)
        mj_data.qacc_warmstart[:] = np.asarray(d.qacc_warmstart)
        mj_data.time = float(d.time)
        if self.n_objects:
            self._write_scene(jax.tree_util.tree_map(np.asarray, state_i.info["scene"]), mj_model)
        if self.look is not None:
            self.look.write_mujoco(jax.tree_util.tree_map(np.asarray, state_i.info["look"]), mj_model)
        mujoco.mj_forward(mj_model, mj_data)

    def _write_scene(self, sp: Dict[str, np.ndarray], mj_model: mujoco.MjModel) -> None:
        """Host: one episode's object fields (state.info["scene"], numpy) into a MuJoCo C model."""
        g, b, v = self.ids.obj_geom, self.ids.obj_body, self.ids.obj_dofs
        mj_model.geom_size[g] = sp["size"]
        mj_model.geom_rgba[g] = sp["rgba"]
        mj_model.body_mass[b] = sp["mass"]
        mj_model.body_inertia[b] = sp["inertia"]
        body_iw, dof_iw = _invweight(sp["mass"], sp["inertia"], np)
        mj_model.body_invweight0[b] = body_iw
        mj_model.dof_invweight0[v] = dof_iw
        # MuJoCo C's contact regularisation reads these too (stale values blow up light objects).
        mj_model.dof_M0[v] = _dof_m0(sp["mass"], sp["inertia"], np)
        mj_model.body_subtreemass[:] = self._subtreemass(sp["mass"], np)
        aabb = _half_extents(self._shape, sp["size"])
        mj_model.geom_aabb[g] = np.concatenate([np.zeros_like(aabb), aabb], -1)
        mj_model.geom_rbound[g] = np.where(self._shape == 0, np.linalg.norm(sp["size"], axis=-1), aabb[:, 2])

    def step_mujoco(self, mj_model: mujoco.MjModel, mj_data: mujoco.MjData, action) -> None:
        """Host: the MuJoCo C peer of `step`'s physics (same mocap and finger rules, same substeps).

        NOT a pure jittable method; no observation or reward. Used by MJX-vs-C tests and tools.
        """
        self._check_action(action)
        a = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
        grip = mj_data.xpos[self.ids.gripper].copy()
        mj_data.mocap_pos[0] = np.clip(grip + a[:3] * self.cfg.action_scale, self.grip_lo, self.grip_hi)
        ctrl = mj_data.qpos[self.ids.finger_qpos] + self._grip_command(a) * 0.05
        mj_data.ctrl[:] = np.clip(ctrl, *scene.FINGER_RANGE)
        mujoco.mj_step(mj_model, mj_data, nstep=self.cfg.substeps)


class ReachEnv(FetchEnv):
    """FetchReach: bring the gripper to a goal drawn within target_range of its start (no objects)."""
    task = "reach"

    def _sizes(self) -> Tuple[int, int]:
        return 10, 3

    def _place(self, keys, size, grip0):
        cfg, (_, k_goal, _) = self.cfg, keys
        return None, None, grip0 + jax.random.uniform(k_goal, (3,), minval=-cfg.target_range, maxval=cfg.target_range)

    def _task_obs(self, data, info, arm):
        grip, grip_velp, gripper_state, gripper_vel = arm
        return jnp.concatenate([grip, gripper_state, grip_velp, gripper_vel]), grip, info["goal"]


class PushEnv(FetchEnv):
    """FetchPush: push one box to a goal on the table, the fingers blocked (docs/design.md, "The push scene")."""
    task = "push"
    n_registered = 1

    def _sizes(self) -> Tuple[int, int]:
        return 25, 3

    def _place(self, keys, size, grip0):
        """Fetch: the object's xy within obj_range of the gripper, at least min_obj_gripper_dist away; the goal's
        within target_range, at the object's height."""
        cfg, (_, k_goal, k_obj) = self.cfg, keys
        offs = jax.random.uniform(k_obj, (16, 2), minval=-cfg.obj_range, maxval=cfg.obj_range)
        ok = jnp.linalg.norm(offs, axis=-1) >= cfg.min_obj_gripper_dist
        off = offs[jnp.argmax(ok)]
        hh = self.half_height(size)
        pos = jnp.concatenate([grip0[:2] + off, scene.TABLE_TOP + hh[:1]])[None]
        quat = jnp.array([[1.0, 0.0, 0.0, 0.0]])
        goal = jnp.concatenate([grip0[:2] + jax.random.uniform(k_goal, (2,), minval=-cfg.target_range,
                                                               maxval=cfg.target_range), pos[0, 2:]])
        return pos, quat, goal

    def _task_obs(self, data, info, arm):
        grip, grip_velp, gripper_state, gripper_vel = arm
        dt = self.cfg.control_dt
        b, v = self.ids.obj_body[0], self.ids.obj_qvel[0]
        obj = data.xpos[b]
        rot = _mat2euler(data.xmat[b])
        velp = data.qvel[v:v + 3] * dt - grip_velp
        velr = data.xmat[b] @ data.qvel[v + 3:v + 6] * dt  # free-joint angular velocity is in the body frame
        obs = jnp.concatenate([grip, obj, obj - grip, gripper_state, rot, velp, velr, grip_velp, gripper_vel])
        return obs, obj, info["goal"]


class DeclutterEnv(FetchEnv):
    """The thesis's decluttering task: push apart a cluttered table so the static camera sees more objects.

    The gripper opens and closes (action[3]); an object that leaves the table is parked out of view and the
    episode goes on; the reward is a thesis Table 7.1 function of contour counts (`set_contours`, or the env's
    own `ray_counter` with cfg.ray_count) and of the registered objects' distance to the gripper.
    """
    task = "declutter"
    reward_range = None  # bounded only through the scene's objects and Table 7.1's scales: no target clip

    def __init__(self, cfg: EnvConfig, num_envs: int = 1):
        super().__init__(cfg, num_envs)
        if cfg.ray_count:
            self.ray_counter = raycount.RayCounter(self.mj_model, self.ids.obj_geom, cfg.ray_count)
        self._grid, self._cell = scene.grid(cfg)
        self._layout_ids()
        self._park_xy = scene.park_xy(self.n_objects).astype(np.float32)
        # Raw reward terms (logged as metrics): off_table only with a penalty, so that runs without one store, and
        # checkpoints of runs from before the field restore, the same per-transition info as before.
        self.reward_terms = REWARD_TERMS + ((OFF_TABLE_TERM,) if cfg.off_table_penalty else ())
        # The info keys compute_reward reads; a learner keeps these per transition for HER.
        self.reward_info_keys = ("contours", "contours_prev", "contours_start")
        if cfg.off_table_penalty:
            self.reward_info_keys += ("off_table",)

    @property
    def n_registered(self) -> int:
        return self.cfg.n_registered

    def _sizes(self) -> Tuple[int, int]:
        r, s = self.n_registered, self.cfg.obs_goal
        return 10 + 6 * r + (s >= 2), 3 * r + (s >= 2)

    def _grip_command(self, action):
        return action[3]

    def _left_table(self, model, data, parked, left, size):
        """A counted part of the episode: the object rests out of view (`_park`) and the episode goes on."""
        parked = parked | left
        return self._park(model, data, parked, size), parked, jnp.zeros((), bool)

    def _measure(self, model, data, info):
        """With cfg.ray_count, the objects the camera sees become the contour count (reset: the starting one)."""
        if self.ray_counter is None:
            return info
        return _with_count(info, self.ray_counter(model, data))

    # ---------------------------------------------------------------- placement
    def _place(self, keys, size, grip0):
        del grip0
        pos, yaw = self._place_declutter(keys[0], size)
        return pos, self._object_quat(yaw), jnp.zeros(3)

    def _layout_ids(self) -> None:
        """Host lookups for the per-episode layout: which slot goes where."""
        cfg, sl = self.cfg, self.slots
        self._stacked = np.array([i for i, x in enumerate(sl) if x.stack >= 0], np.int32)
        self._stack_of = np.array([sl[i].stack for i in self._stacked], np.int32)
        self._member = np.zeros((cfg.n_stacks, len(sl)), bool)  # [stack, slot]
        self._member[self._stack_of, self._stacked] = True
        self._open = np.array([i for i, x in enumerate(sl) if x.role == "free"], np.int32)
        behind = sorted((x.anchor, i) for i, x in enumerate(sl) if x.role == "behind")
        self._behind = np.array([i for _, i in behind], np.int32)
        self._anchor = np.array([a for a, _ in behind], np.int32)
        # Unit per slot (one yaw each): stacks 0..S-1, then free objects, then objects behind stacks.
        unit = np.zeros(len(sl), np.int32)
        unit[self._stacked] = self._stack_of
        unit[self._open] = cfg.n_stacks + np.arange(len(self._open))
        unit[self._behind] = cfg.n_stacks + len(self._open) + np.arange(len(self._behind))
        self._unit = unit
        self._plain = cfg.stack_cover == 0 and len(self._behind) == 0
        if not self._plain:
            self._pairs, self._singles = scene.tiling(cfg)
            self._ny = len(self._grid) // len(np.unique(self._grid[:, 0]))

    def _footprint(self, size: jax.Array, yaw: jax.Array, u: jax.Array = None) -> jax.Array:
        """Footprint radius of each object, or with `u` (..., 2) unit directions its support along u: how far
        the footprint reaches that way (boxes upright, capsules lying along their yaw)."""
        shape = jnp.asarray(self._shape)
        if u is None:
            return jnp.where(shape == 0, jnp.hypot(size[:, 0], size[:, 1]),
                             jnp.where(shape == 1, size[:, 0], size[:, 0] + size[:, 1]))
        along = jnp.abs(u[..., 0] * jnp.cos(yaw) + u[..., 1] * jnp.sin(yaw))
        across = jnp.abs(-u[..., 0] * jnp.sin(yaw) + u[..., 1] * jnp.cos(yaw))
        return jnp.where(shape == 0, along * size[:, 0] + across * size[:, 1],
                         jnp.where(shape == 1, size[:, 0], size[:, 0] + along * size[:, 1]))

    def _place_plain(self, key: jax.Array, size: jax.Array):
        """Plain layout (stack_cover = 0, no objects behind stacks): stacks and free objects on random cells."""
        cfg, n_s = self.cfg, self.cfg.n_stacks
        k_cell, k_jit, k_yaw = jax.random.split(key, 3)
        n_units = n_s + len(self._open)
        cells = jax.random.permutation(k_cell, len(self._grid))[:n_units]
        centres = jnp.asarray(self._grid, jnp.float32)[cells]
        centres = centres + jax.random.uniform(k_jit, centres.shape, minval=-1.0, maxval=1.0) * cfg.cell_jitter
        yaw = jax.random.uniform(k_yaw, (n_units,), minval=-np.pi, maxval=np.pi)[self._unit]
        return centres[self._unit], yaw

    def _place_declutter(self, key: jax.Array, size: jax.Array):
        """Object positions and yaws (docs/design.md, "Placement and occlusion").

        Every stack takes a pair of neighbouring grid cells along x; objects behind stacks sit in the stack's
        view shadow: along the camera ray, past the stack's far side by `behind_gap`. Free objects take the
        remaining cells. Each unit moves randomly within its cell as far as its footprint allows.
        """
        cfg, cell, n_s = self.cfg, self._cell, self.cfg.n_stacks
        if self._plain:
            xy, yaw = self._place_plain(key, size)
            return jnp.concatenate([xy, self._stack_z(size)[:, None]], -1), yaw
        centres = jnp.asarray(self._grid, jnp.float32)
        k_cell, k_jit, k_yaw = jax.random.split(key, 3)
        k_tile, k_pair, k_free = jax.random.split(k_cell, 3)
        k_stack, k_open = jax.random.split(k_jit)
        # A tiling per y-row (pairs and singles are listed row by row), then a random choice of cells.
        flip = jax.random.bernoulli(k_tile, 0.5, (self._ny,))
        n_p, n_1 = self._pairs.shape[1], self._singles.shape[1]
        pairs = jnp.where(jnp.repeat(flip, n_p // self._ny)[:, None], self._pairs[1], self._pairs[0])
        singles = jnp.where(jnp.repeat(flip, n_1 // self._ny), self._singles[1], self._singles[0])
        pairs = pairs[jax.random.permutation(k_pair, n_p)]
        pool = jnp.concatenate([singles, pairs[n_s:].reshape(-1)])
        free_cells = pool[jax.random.permutation(k_free, pool.shape[0])][:len(self._open)]
        n_units = n_s + len(self._open) + len(self._behind)
        yaw = jax.random.uniform(k_yaw, (n_units,), minval=-np.pi, maxval=np.pi)[self._unit]
        radius = self._footprint(size, yaw)
        # Stacks and free objects: the cell centre plus up to cell_jitter, as far as the footprint leaves 3 mm.
        member = jnp.asarray(self._member)
        r_stack = jnp.where(member, radius, 0.0).max(-1, initial=0.0)
        slack = lambda r: jnp.clip(cell / 2 - r - 0.003, 0.0, cfg.cell_jitter)[:, None]
        stack_xy = centres[pairs[:n_s, 0]] + jax.random.uniform(k_stack, (n_s, 2), minval=-1, maxval=1) * slack(r_stack)
        open_xy = centres[free_cells] + jax.random.uniform(
            k_open, (len(self._open), 2), minval=-1, maxval=1) * slack(radius[self._open])
        # Behind stack a: along the ray from the camera through the stack, separated along that ray.
        a, b = self._anchor, self._behind
        s_xy = stack_xy[a]
        ray = s_xy - jnp.asarray(scene.camera_pos()[:2], jnp.float32)
        ray = ray / jnp.linalg.norm(ray, axis=-1, keepdims=True)
        reach = self._footprint(size, yaw, ray[:, None, :])  # (n_behind, n_objects)
        reach_stack = jnp.where(member[a], reach, 0.0).max(-1, initial=0.0)
        reach_self = reach[jnp.arange(len(b)), b]
        b_xy = s_xy + ray * (reach_stack + cfg.behind_gap + reach_self)[:, None]
        # Keep stack and shadow object inside their y-row (the ray leans up to ~20° sideways).
        row = centres[pairs[a, 0], 1]
        lo = jnp.minimum(s_xy[:, 1] - r_stack[a], b_xy[:, 1] - radius[b])
        hi = jnp.maximum(s_xy[:, 1] + r_stack[a], b_xy[:, 1] + radius[b])
        shift = jnp.maximum(0.0, row - cell / 2 + 0.002 - lo) - jnp.maximum(0.0, hi - (row + cell / 2 - 0.002))
        stack_xy = stack_xy.at[a, 1].add(shift)
        b_xy = b_xy.at[:, 1].add(shift)
        xy = jnp.zeros((self.n_objects, 2), jnp.float32)
        xy = xy.at[self._stacked].set(stack_xy[self._stack_of]).at[self._open].set(open_xy).at[b].set(b_xy)
        return jnp.concatenate([xy, self._stack_z(size)[:, None]], -1), yaw

    def _stack_z(self, size: jax.Array) -> jax.Array:
        """Centre heights: table top + the heights of the objects below in the same stack + own half height."""
        hh = self.half_height(size)
        below = np.array([[1.0 if (p.stack == q.stack and p.stack >= 0 and p.level < q.level) else 0.0
                           for p in self.slots] for q in self.slots], np.float32).reshape(self.n_objects, -1)
        return scene.TABLE_TOP + jnp.asarray(below) @ (2 * hh) + hh

    def _object_quat(self, yaw: jax.Array) -> jax.Array:
        """World quaternions: yaw about z; capsules additionally lie down (their axis onto body x)."""
        qyaw = jnp.stack([jnp.cos(yaw / 2), 0 * yaw, 0 * yaw, jnp.sin(yaw / 2)], -1)
        lie = jnp.array([np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0])
        qlie = jax.vmap(quat_mul, (0, None))(qyaw, lie)
        return jnp.where((jnp.asarray(self._shape) == 2)[:, None], qlie, qyaw)

    def _park(self, model: mjx.Model, data: mjx.Data, parked: jax.Array, size: jax.Array) -> mjx.Data:
        """Objects flagged in `parked` (n_objects,) at rest at their parking places (scene.park_xy: behind
        scene_cam, far beyond the gripper's reach), upright on the table top's collision plane, which is infinite
        (the floor does not collide): the only surface in the scene an object can rest on.

        Their poses come from MJX's kinematics at the new qpos. Every other body keeps the poses the physics left
        (one substep behind qpos, as mjx.step leaves them), so a step without a parked object is unchanged.
        """
        adr = jnp.asarray(self.ids.obj_qpos)[:, None] + jnp.arange(7)
        dofs = jnp.asarray(self.ids.obj_dofs)
        xyz = jnp.concatenate([jnp.asarray(self._park_xy), (scene.TABLE_TOP + self.half_height(size))[:, None]], -1)
        pose = jnp.concatenate([xyz, self._object_quat(jnp.zeros(self.n_objects))], -1).astype(data.qpos.dtype)
        keep = parked[:, None]
        moved = data.replace(
            qpos=data.qpos.at[adr].set(jnp.where(keep, pose, data.qpos[adr])),
            qvel=data.qvel.at[dofs].set(jnp.where(keep, 0.0, data.qvel[dofs])),
            qacc_warmstart=data.qacc_warmstart.at[dofs].set(jnp.where(keep, 0.0, data.qacc_warmstart[dofs])))
        kin = self._kinematics(model, moved)
        body = jnp.zeros(self.mj_model.nbody, bool).at[self.ids.obj_body].set(parked)
        geom = jnp.zeros(self.mj_model.ngeom, bool).at[self.ids.obj_geom].set(parked)
        pick = lambda mask, new, old: jnp.where(mask.reshape(mask.shape + (1,) * (new.ndim - 1)), new, old)
        poses = {f: pick(body, getattr(kin, f), getattr(data, f)) for f in ("xpos", "xquat", "xmat", "xipos", "ximat")}
        poses.update({f: pick(geom, getattr(kin, f), getattr(data, f)) for f in ("geom_xpos", "geom_xmat")})
        return moved.replace(**poses)


    # ---------------------------------------------------------------- observations, rewards
    def _task_obs(self, data, info, arm):
        """Structures 1..3 of thesis Table 7.2 (docs/design.md, "Observation and goal sizes")."""
        cfg, (grip, grip_velp, gripper_state, gripper_vel) = self.cfg, arm
        reg = data.xpos[self.ids.obj_body[:self.n_registered]]
        parts = [grip, gripper_state, grip_velp, gripper_vel, reg.ravel(), (reg - grip).ravel()]
        # The reward reads only |ag_i - dg_i|, so swapping the sides leaves every real reward as it is. What
        # changes is HER: it relabels desired goals with achieved ones, so with the gripper achieved it teaches
        # reaching, and with the registered objects achieved it teaches nothing the arm can do.
        ag_parts, dg_parts = [reg.ravel()], [jnp.tile(grip, self.n_registered)]
        if cfg.goal_side == "gripper":
            ag_parts, dg_parts = dg_parts, ag_parts
        if cfg.obs_goal >= 2:
            target = info["contours_prev"] if cfg.obs_goal == 2 else info["contours_max"]
            parts.append(info["contours"][None])
            ag_parts.append(info["contours"][None])
            dg_parts.append(target[None])
        return tuple(jnp.concatenate(p) for p in (parts, ag_parts, dg_parts))

    def compute_terms(self, achieved_goal, desired_goal, info) -> Dict[str, jax.Array]:
        """Raw terms of thesis Table 7.1 (docs/design.md fixes the readings). Broadcasts over leading axes."""
        r = self.n_registered
        batch = achieved_goal.shape[:-1]
        pa = achieved_goal[..., :3 * r].reshape(batch + (r, 3))
        pd = desired_goal[..., :3 * r].reshape(batch + (r, 3))
        near = (jnp.linalg.norm(pa - pd, axis=-1) < self.cfg.near_threshold).sum(-1).astype(jnp.float32)
        current = achieved_goal[..., 3 * r] if self.cfg.obs_goal >= 2 else info["contours"]
        prev, start = info["contours_prev"], info["contours_start"]
        terms = {"contours_vs_prev": current - prev, "contours_vs_start": current - start,
                 "near_registered": near, "increase": jnp.sign(current - prev)}
        if OFF_TABLE_TERM in self.reward_terms:  # a per-transition fact, so a relabelled goal pays it too
            terms[OFF_TABLE_TERM] = jnp.asarray(info["off_table"], jnp.float32)
        return terms

    def _reward_and_terms(self, achieved_goal, desired_goal, info):
        terms = self.compute_terms(achieved_goal, desired_goal, info)
        cfgs = self.run_cfgs or (self.cfg,)  # a many-run program's runs may pay different Table 7.1 functions
        paid = [k for k in terms if any(_scale(c, k) for c in cfgs)]
        reward = sum(variants.per_run(cfgs, lambda c, k=k: _scale(c, k)) * terms[k] for k in paid)
        return jnp.asarray(reward, jnp.float32), terms

    def is_success(self, achieved_goal, desired_goal) -> jax.Array:
        """Current contours >= the contour target (structures 2/3), or every registered object within
        near_threshold of the gripper (structure 1)."""
        r = self.n_registered
        if self.cfg.obs_goal >= 2:
            return (achieved_goal[..., 3 * r] >= desired_goal[..., 3 * r]) & (achieved_goal[..., 3 * r] > 0)
        batch = achieved_goal.shape[:-1]
        d = jnp.linalg.norm((achieved_goal - desired_goal).reshape(batch + (r, 3)), axis=-1)
        return (d < self.cfg.near_threshold).all(-1)


def _scale(cfg: EnvConfig, term: str) -> float:
    """The scale of a raw reward term in ``cfg``'s reward: Table 7.1's, or the off-table penalty."""
    return -cfg.off_table_penalty if term == OFF_TABLE_TERM else REWARD_SCALES[cfg.reward].get(term, 0.0)


class AutoReset:
    """Resets finished episodes: jnp.where(done, fresh, cur) on data, obs and info.

    The returned state keeps the finished step's reward, done and metrics; its info carries `final_obs`,
    the observation before the reset (HER needs the last achieved goal). Contour counts restart with the
    fresh episode (unmeasured).
    """

    def __init__(self, env: GoalEnv):
        self.env = env

    def __getattr__(self, name):
        return getattr(self.env, name)

    def reset(self, key: jax.Array) -> State:
        state = self.env.reset(key)
        return state.replace(info={**state.info, "final_obs": state.obs})

    def step(self, state: State, action: jax.Array) -> State:
        info = {k: v for k, v in state.info.items() if k != "final_obs"}
        cur = self.env.step(state.replace(info=info), action)
        key, sub = jax.random.split(cur.info["rng"])
        fresh = self.env.reset(sub)
        fresh = fresh.replace(info={**fresh.info, "rng": key})
        done = cur.done > 0
        pick = lambda f, c: jnp.where(done, f, c)
        data = cur.data.where(done, fresh.data)  # Warp's shared contact buffer is not per env: Data.where knows
        obs = jax.tree_util.tree_map(pick, fresh.obs, cur.obs)
        new_info = jax.tree_util.tree_map(pick, fresh.info, {**cur.info, "rng": key})
        return cur.replace(data=data, obs=obs, info={**new_info, "final_obs": cur.obs})


# -------------------------------------------------------------------- backends
def _with_count(info: Dict[str, Any], counts) -> Dict[str, Any]:
    """info with a new contour count: the first after reset sets current, previous, starting and max; later
    ones shift current into previous and raise max (FetchEnv.set_contours)."""
    c = jnp.asarray(counts, jnp.float32).reshape(())
    measured = info["contours_measured"]
    return {**info,
            "contours": c,
            "contours_prev": jnp.where(measured, info["contours"], c),
            "contours_start": jnp.where(measured, info["contours_start"], c),
            "contours_max": jnp.where(measured, jnp.maximum(info["contours_max"], c), c),
            "contours_measured": jnp.ones((), bool)}


def overflow_flags(bits: jax.Array) -> Dict[str, jax.Array]:
    """`WARP_FLAGS` of MuJoCo Warp's per-env overflow bitfield (`data._impl.overflow`): a budget overflowed,
    the solver hit its iteration limit, a line search hit its own (docs/design.md, "Iteration limits")."""
    return {"overflow": (bits & WARP_BUDGET_BITS) != 0, "solver_limit": (bits & WARP_SOLVER_LIMIT) != 0,
            "ls_limit": (bits & WARP_LS_LIMIT) != 0}


def clear_limits(bits: jax.Array) -> jax.Array:
    """The bitfield without its iteration-limit bits (the budget bits stay)."""
    return bits & ~WARP_LIMIT_BITS


def _quiet_limits(mx: mjx.Model) -> mjx.Model:
    """Host: a Warp model whose kernels do not print when the solver or a line search hits its iteration limit
    (MuJoCo Warp prints per world and substep unless opt.warn_overflow clears the bit; the step metrics count
    them). Budget overflows still print: they drop contacts."""
    warn = mx.opt._impl.warn_overflow  # pylint: disable=protected-access (compiled into the kernels: static)
    return mx.tree_replace({"opt._impl.warn_overflow": warn & ~WARP_LIMIT_BITS})


def resolve_impl(impl: str) -> str:
    """Host: "jax" or "warp" for cfg.impl; "auto" is warp when it is installed and device 0 is a CUDA GPU.
    (EnvConfig.validate already refused "warp" without warp-lang, in one line.)"""
    if impl == "auto":
        return "warp" if config.warp_installed() and _cuda_device0() else "jax"
    return impl


def _sequential_under_vmap(fn):
    """fn(model, data), whose batching rule is a `lax.map` over the batch instead of a vectorised body.

    Measured on a 2-core CPU with jax 0.10.2 and mujoco-mjx 3.17.0: `smooth.kinematics` of `single` takes 1.4 ms
    for 8 envs one after another and 254 ms vmapped (the rest of `mjx.step` costs the same either way), so
    one vmapped physics step of 8 envs took 250 ms against 3.4 ms mapped. Arguments that are not batched (the
    shared model of `reach`) are closed over, not broadcast. The result is the same function of each env's inputs.
    Nested vmaps (several runs of a batch) map within maps: two vmaps of a vectorised body took 200 times as long.
    """
    fn = jax.custom_batching.custom_vmap(fn)

    @fn.def_vmap
    def _rule(axis_size, in_batched, *args):
        del axis_size
        leaves, tree = jax.tree_util.tree_flatten(args)
        flags = jax.tree_util.tree_leaves(in_batched)

        def one(xs):
            it = iter(xs)
            # fn, not fn.fun: under a second vmap (make_train's runs) this body maps again rather than vectorise
            return fn(*jax.tree_util.tree_unflatten(tree, [next(it) if b else x for x, b in zip(leaves, flags)]))

        out = jax.lax.map(one, [x for x, b in zip(leaves, flags) if b])
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return fn


def _cuda_device0() -> bool:
    """jax.devices()[0] is a CUDA GPU (Warp has no ROCm backend, so platform "gpu" alone is not enough)."""
    try:
        return jax.devices()[0] in jax.devices("cuda")
    except RuntimeError:  # no CUDA backend
        return False


# -------------------------------------------------------------------- pure helpers
_PALETTE = np.array([[0.85, 0.2, 0.2], [0.2, 0.6, 0.9], [0.95, 0.75, 0.1], [0.3, 0.75, 0.3],
                     [0.6, 0.3, 0.8], [0.95, 0.5, 0.15], [0.1, 0.7, 0.7], [0.9, 0.4, 0.6]], np.float32)


def _mass_inertia(shape: np.ndarray, size: jax.Array, density: float):
    """Mass and diagonal inertia (body frame) of box (half extents), sphere (r), capsule (r, half-length
    along body z)."""
    a, b, c = size[:, 0], size[:, 1], size[:, 2]
    m_box = density * 8 * a * b * c
    i_box = m_box[:, None] / 3 * jnp.stack([b**2 + c**2, a**2 + c**2, a**2 + b**2], -1)
    r, h = size[:, 0], size[:, 1]
    m_sph = density * 4 / 3 * np.pi * r**3
    i_sph = jnp.repeat((0.4 * m_sph * r**2)[:, None], 3, -1)
    m_cyl = density * np.pi * r**2 * 2 * h
    i_axis = m_cyl * r**2 / 2 + m_sph * 0.4 * r**2
    i_perp = m_cyl * (r**2 / 4 + (2 * h)**2 / 12) + m_sph * (0.4 * r**2 + h**2 + 0.75 * h * r)
    m_cap = m_cyl + m_sph
    i_cap = jnp.stack([i_perp, i_perp, i_axis], -1)
    s = jnp.asarray(shape)
    mass = jnp.where(s == 0, m_box, jnp.where(s == 1, m_sph, m_cap))
    inertia = jnp.where((s == 0)[:, None], i_box, jnp.where((s == 1)[:, None], i_sph, i_cap))
    return mass, inertia


def _invweight(mass, inertia, xp=jnp):
    """MuJoCo's body_invweight0 (n, 2) and dof_invweight0 (n, 6) of free bodies with diagonal inertia:
    1/m for translation and mean(1/I) for rotation (what mj_setConst computes for a lone free body)."""
    trans, rot = 1.0 / mass, xp.mean(1.0 / inertia, axis=-1)
    body = xp.stack([trans, rot], -1)
    dof = xp.concatenate([xp.repeat(trans[:, None], 3, -1), xp.repeat(rot[:, None], 3, -1)], -1)
    return body, dof


def _dof_m0(mass, inertia, xp=jnp):
    """dof_M0 (n, 6) of free bodies with diagonal inertia: the diagonal of their mass matrix."""
    return xp.concatenate([xp.repeat(mass[:, None], 3, -1), inertia], -1)


def _half_extents(shape: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Geom-frame half extents (aabb) of box / sphere / capsule from geom_size (NumPy, host)."""
    r, h = size[:, 0], size[:, 1]
    sph = np.stack([r, r, r], -1)
    cap = np.stack([r, r, r + h], -1)
    return np.where((shape == 0)[:, None], size, np.where((shape == 1)[:, None], sph, cap))


def _mat2euler(mat: jax.Array) -> jax.Array:
    """Euler angles of a rotation matrix, the convention of gymnasium-robotics `rotations.mat2euler`."""
    cy = jnp.sqrt(mat[2, 2] ** 2 + mat[1, 2] ** 2)
    ok = cy > 1e-6
    ez = jnp.where(ok, -jnp.arctan2(mat[0, 1], mat[0, 0]), -jnp.arctan2(-mat[1, 0], mat[1, 1]))
    ey = -jnp.arctan2(-mat[0, 2], cy)
    ex = jnp.where(ok, -jnp.arctan2(mat[1, 2], mat[2, 2]), 0.0)
    return jnp.stack([ex, ey, ez])
