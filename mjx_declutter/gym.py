"""Gymnasium envs over the batched JAX env (docs/gymnasium.md), registered on import as `MjxDeclutter/<id>`.

`MjxDeclutterVectorEnv` is a `gymnasium.vector.VectorEnv` whose whole batch steps as one jitted call:
jit(vmap(`next_step`)), env.step with gymnasium's NEXT_STEP autoreset inside the call. `MjxDeclutterEnv` is one
env over a batch of one, GoalEnv-style, for libraries that want a single env (Stable-Baselines3's HER). Both take
and return numpy, observe goal-env dicts (`observation`, `achieved_goal`, `desired_goal`) and offer the env's own
`compute_reward` on numpy goals.

NOT a jittable module: it is the host side of the env. Episodes never terminate (success does not end a Fetch
episode); they are truncated at `episode_length` steps, or at a physics blow-up (`info["blowup"]`, whose step
pays 0), and the next step starts a fresh episode, the one `env.AutoReset` would start. `reset(seed=s)` starts
the episodes `jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(s), num_envs))` would.
"""
from __future__ import annotations

import functools
import os
from typing import Any, Callable, Dict, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

try:
    import gymnasium
except ImportError as e:  # the [gym] extra
    raise ImportError("mjx_declutter.gym needs gymnasium >= 1.0: pip install 'mjx-declutter[gym]'") from e
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from mjx_declutter import config, render
from mjx_declutter.config import EnvConfig
from mjx_declutter.env import GoalEnv, State, make_env

NAMESPACE = "MjxDeclutter"
# Registered ids (NAMESPACE/<id>) and the preset each builds. Declutter-v0 is the thesis's `single` table.
IDS = {"Reach-v0": "reach", "Push-v0": "push", "Declutter-v0": "single", "Declutter-Single-v0": "single",
       "Declutter-Multi-v0": "multi", "Declutter-Dense-v0": "dense"}
# A gym env has no perception loop, so a declutter env counts what the camera sees itself (raycount.py) unless
# ray_count is given: 60 rows, as the clone recipe. With ray_count=0 the counts stay 0 and only
# near_registered and off_table pay.
DECLUTTER_RAY_COUNT = 60
SEED_LIMIT = 2**32  # jax.random.PRNGKey keeps 32 bits of a seed without jax_enable_x64


def env_config(preset: str = "single", max_episode_steps: Optional[int] = None, **overrides) -> EnvConfig:
    """The EnvConfig of a gym env: `preset` with EnvConfig field overrides (validated). `max_episode_steps` is
    gymnasium's name for `episode_length`; a declutter preset counts with DECLUTTER_RAY_COUNT ray rows unless
    `ray_count` is given."""
    if max_episode_steps is not None:
        if overrides.get("episode_length", max_episode_steps) != max_episode_steps:
            raise ValueError(f"max_episode_steps ({max_episode_steps}) and episode_length "
                             f"({overrides['episode_length']}) name the same field: pass one")
        overrides["episode_length"] = max_episode_steps
    cfg = config.preset(preset, **overrides)
    if cfg.task == "declutter" and "ray_count" not in overrides:
        cfg = config.preset(preset, ray_count=DECLUTTER_RAY_COUNT, **overrides)
    return cfg


def next_step(env: GoalEnv, state: State, action: jax.Array) -> State:
    """One env under gymnasium's NEXT_STEP autoreset (pure, unbatched).

    A state whose last step ended its episode (`done`) becomes the fresh episode that `env.AutoReset` would
    start (its key split from info["rng"]), with reward 0 and done 0, and the action is ignored; any other
    state takes env.step. Both are computed and one is kept (shapes never change under jit).
    """
    cur = env.step(state, action)
    key, sub = jax.random.split(state.info["rng"])
    fresh = env.reset(sub)
    fresh = fresh.replace(info={**fresh.info, "rng": key})
    ended = state.done > 0
    out = jax.tree_util.tree_map(lambda f, c: jnp.where(ended, f, c), fresh.replace(data=None), cur.replace(data=None))
    return out.replace(data=cur.data.where(ended, fresh.data))  # Warp's shared contact buffer: Data.where knows


def _host_view(env: GoalEnv, states: State) -> Dict[str, Any]:
    """What a gym step returns of a batch of states: obs, reward, truncated and the gym info (pure)."""
    info = {"is_success": states.metrics["is_success"] > 0, "blowup": states.info["blowup"], "t": states.info["t"],
            **{k: states.info[k] for k in env.reward_info_keys}}
    return {"obs": states.obs, "reward": states.reward, "truncated": states.done > 0, "info": info}


class Compiled(NamedTuple):
    env: GoalEnv
    reset: Callable  # keys (n, 2) -> (states, their host view)
    step: Callable  # (states, actions (n, action_size)) -> (states, host view): jit(vmap(next_step))
    reward: Callable  # jit(env.compute_reward)


@functools.lru_cache(maxsize=8)
def compiled(cfg: EnvConfig, num_envs: int) -> Compiled:
    """The JAX env of (cfg, num_envs) and its jitted functions, shared by every gym env of that config (the env
    is stateless: gymnasium's checker and make_vec build several)."""
    env = make_env(cfg, num_envs=num_envs)

    def reset(keys):
        states = jax.vmap(env.reset)(keys)
        return states, _host_view(env, states)

    def step(states, actions):
        states = jax.vmap(functools.partial(next_step, env))(states, actions)
        return states, _host_view(env, states)

    return Compiled(env, jax.jit(reset), jax.jit(step), jax.jit(env.compute_reward))


def _goal_space(env: GoalEnv) -> spaces.Dict:
    box = lambda n: spaces.Box(-np.inf, np.inf, (n,), np.float32)
    return spaces.Dict({"observation": box(env.obs_size), "achieved_goal": box(env.goal_size),
                        "desired_goal": box(env.goal_size)})


def _check_actions(actions, shape) -> np.ndarray:
    """Host: actions as float32 of `shape`, finite, or a one-line ValueError (the env clips them to [-1, 1])."""
    a = np.asarray(actions, np.float32)
    if a.shape != shape:
        raise ValueError(f"actions must have shape {shape}, got {a.shape}")
    if not np.isfinite(a).all():
        bad = np.argwhere(~np.isfinite(a))
        raise ValueError(f"actions must be finite, got {len(bad)} non-finite value(s), the first at index "
                         f"{tuple(bad[0].tolist())}")
    return a


def _check_seed(seed) -> int:
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or not 0 <= seed < SEED_LIMIT:
        raise ValueError(f"seed must be an int in [0, 2**32) or None, got {seed!r}")
    return int(seed)


def _open_renderer(env: GoalEnv, height: int, width: int) -> render.BatchRenderer:
    """The scene camera with the arm shown (as play.py films it), or one line saying why EGL could not open."""
    try:
        return render.BatchRenderer(env, render.RenderConfig(height, width, hide_robot=False))
    except ValueError:  # RenderConfig's own one-line message (size)
        raise
    except Exception as e:  # what MuJoCo or PyOpenGL raise without a working EGL
        why = " ".join(str(e).split())
        raise gymnasium.error.DependencyNotInstalled(
            f"render_mode='rgb_array' needs MuJoCo's EGL renderer (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}), "
            f"which failed ({type(e).__name__}: {why}); on Debian/Ubuntu: apt-get install libegl1 libegl-mesa0 "
            "libgl1-mesa-dri") from None


def _info_values(env: GoalEnv, info) -> Dict[str, np.ndarray]:
    """The reward's info keys (env.reward_info_keys) of a gym info: a dict of arrays or of one env's scalars,
    or a sequence of such dicts (SB3's HER passes one per transition); reach and push read none."""
    keys = env.reward_info_keys
    try:
        if not keys:
            return {}
        if isinstance(info, dict):
            return {k: np.asarray(info[k], np.float32) for k in keys}
        return {k: np.asarray([d[k] for d in info], np.float32) for k in keys}
    except (KeyError, TypeError):
        raise ValueError(f"compute_reward of task {env.cfg.task!r} needs info with keys {keys} "
                         "(a step's info, or a sequence of them)") from None


class MjxDeclutterVectorEnv(VectorEnv):
    """`num_envs` envs of one preset as a gymnasium VectorEnv: one jitted call per step, NEXT_STEP autoreset.

    kwargs are EnvConfig fields (`episode_length`, `reward`, `ray_count`, `impl`, ...) over the preset. `env` is
    the JAX GoalEnv and `state` the batched `State` on the device, for what the numpy API leaves out.
    """
    metadata = {"render_modes": ["rgb_array"], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, preset: str = "single", render_mode: Optional[str] = None,
                 max_episode_steps: Optional[int] = None, width: int = 320, height: int = 240, **overrides):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        cfg = env_config(preset, max_episode_steps, **overrides)
        self._fns = compiled(cfg, num_envs)
        self.env, self.num_envs, self.render_mode = self._fns.env, num_envs, render_mode
        self.metadata = {**self.metadata, "render_fps": 1.0 / cfg.control_dt}
        self.single_observation_space = _goal_space(self.env)
        self.single_action_space = spaces.Box(-1.0, 1.0, (self.env.action_size,), np.float32)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.state: Optional[State] = None
        self._renderer = _open_renderer(self.env, height, width) if render_mode else None

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        super().reset(seed=None if seed is None else _check_seed(seed))
        return self.start(seed if seed is not None else int(self.np_random.integers(SEED_LIMIT)), options)

    def start(self, seed: int, options: Optional[dict] = None):
        """(obs, info) of fresh episodes from PRNGKey(seed), split over the envs."""
        if options:
            raise ValueError(f"reset takes no options, got {sorted(options)}")
        keys = jax.random.split(jax.random.PRNGKey(_check_seed(seed)), self.num_envs)
        self.state, out = self._fns.reset(keys)
        out = _to_numpy(out)
        return out["obs"], out["info"]

    def step(self, actions):
        actions = _check_actions(actions, (self.num_envs, self.env.action_size))
        if self.state is None:
            raise gymnasium.error.ResetNeeded("call reset() before step()")
        self.state, out = self._fns.step(self.state, actions)
        out = _to_numpy(out)
        return out["obs"], out["reward"], np.zeros(self.num_envs, bool), out["truncated"], out["info"]

    def compute_reward(self, achieved_goal, desired_goal, info) -> np.ndarray:
        """The env's reward of (possibly relabelled) numpy goals; broadcasts over their leading axes. `info` is a
        step's info, a sequence of one env's infos (SB3's HER passes one per transition), or None for reach and
        push, which read none."""
        ag, dg = np.asarray(achieved_goal, np.float32), np.asarray(desired_goal, np.float32)
        goal = (self.env.goal_size,)
        if ag.shape[-1:] != goal or dg.shape[-1:] != goal:
            raise ValueError(f"goals must end in the goal size {goal}, got {ag.shape} and {dg.shape}")
        return np.array(self._fns.reward(ag, dg, _info_values(self.env, info)))[()]

    def render(self):
        """A tuple of num_envs (height, width, 3) uint8 images from the scene camera, or None without render_mode."""
        if self._renderer is None:
            gymnasium.logger.warn("render() without render_mode: make the env with render_mode='rgb_array'")
            return None
        if self.state is None:
            raise gymnasium.error.ResetNeeded("call reset() before render()")
        rgb, _ = self._renderer.render(self.state, segmentation=False)
        return tuple(rgb)

    def close_extras(self, **kwargs):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def _to_numpy(out):
    """A host view as writable numpy arrays, copied off the device at once."""
    return jax.tree_util.tree_map(np.array, jax.device_get(out))


class MjxDeclutterEnv(gymnasium.Env):
    """One env of a preset, GoalEnv-style: a batch of one of `MjxDeclutterVectorEnv` (the same kwargs, no
    num_envs). Step it again after truncation and it starts a fresh episode; call reset as usual."""
    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, preset: str = "single", render_mode: Optional[str] = None,
                 max_episode_steps: Optional[int] = None, width: int = 320, height: int = 240, **overrides):
        self.vector = MjxDeclutterVectorEnv(1, preset, render_mode, max_episode_steps, width, height, **overrides)
        self.env, self.render_mode = self.vector.env, render_mode
        self.metadata = {**self.metadata, "render_fps": self.vector.metadata["render_fps"]}
        self.observation_space = self.vector.single_observation_space
        self.action_space = self.vector.single_action_space

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        super().reset(seed=None if seed is None else _check_seed(seed))
        obs, info = self.vector.start(seed if seed is not None else int(self.np_random.integers(SEED_LIMIT)),
                                      options)
        return _first(obs), _first(info)

    def step(self, action):
        action = _check_actions(action, (self.env.action_size,))
        obs, reward, terminated, truncated, info = self.vector.step(action[None])
        return _first(obs), float(reward[0]), bool(terminated[0]), bool(truncated[0]), _first(info)

    def compute_reward(self, achieved_goal, desired_goal, info) -> np.ndarray:
        return self.vector.compute_reward(achieved_goal, desired_goal, info)

    compute_reward.__doc__ = MjxDeclutterVectorEnv.compute_reward.__doc__

    def render(self):
        frames = self.vector.render()
        return None if frames is None else frames[0]

    def close(self):
        self.vector.close()


def _first(tree: Dict[str, Any]) -> Dict[str, Any]:
    """Env 0 of a dict of batched numpy arrays."""
    return {k: v[0] for k, v in tree.items()}


def register() -> None:
    """Register NAMESPACE/<id> for each of IDS (single env and vector entry point); runs on import."""
    for name, preset in IDS.items():
        if f"{NAMESPACE}/{name}" not in gymnasium.registry:
            gymnasium.register(f"{NAMESPACE}/{name}", entry_point=f"{__name__}:MjxDeclutterEnv",
                               vector_entry_point=f"{__name__}:MjxDeclutterVectorEnv", kwargs={"preset": preset})


register()
