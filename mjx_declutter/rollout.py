"""Rollouts of any policy on a GoalEnv, and the scripted policies that baselines and demonstrations play.

A policy here is ``act(states, key) -> (n, action_size)`` env actions in [-1, 1] for a batch of env states: the
scripted ``random``, ``noop`` and ``sweep`` (two lateral passes across the table at the height of the stack
tops; the demonstrations of ``--demo-envs`` and ``--dagger``), or a learner's mean policy
(``ddpg_her.Policy.mean``). ``run_episode`` and ``rollout`` play one from fresh scenes; play.py films them and
experiments/objects_revealed.py compares them.
"""
from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from mjx_declutter import scene

Act = Callable[[object, jax.Array], jax.Array]  # act(states, key) -> (n, action_size) actions in [-1, 1]
SCRIPTED = ("random", "noop", "sweep")


# ---------------------------------------------------------------------------------- scripted policies
def random_policy(env) -> Act:
    return lambda states, key: jax.random.uniform(key, (states.obs["observation"].shape[0], env.action_size),
                                                  minval=-1.0, maxval=1.0)


def noop_policy(env) -> Act:
    return lambda states, key: jnp.zeros((states.obs["observation"].shape[0], env.action_size))


def sweep_height(cfg) -> float:
    """Grip-point height of the sweep: fingertips at the middle of the object on a stack's bottom box."""
    if hasattr(cfg, "base_half_height"):  # flat bottom boxes under a covering box (scene occlusion)
        middle = scene.TABLE_TOP + 2 * cfg.base_half_height[1] + cfg.free_size[0]
    else:  # equal stacked objects of half-size up to size_max
        middle = scene.TABLE_TOP + 3 * cfg.size_max
    return middle + scene.FINGER_HALF_LENGTH


def sweep_policy(env) -> Act:
    """A scripted sweep: two lateral passes across the spawn area (y, across the camera's view) at the height
    of the objects stacked on a bottom box, the first on the arm's side, the second nearer the camera. A
    P-controller follows waypoints on a schedule in fractions of the episode (sweep_height gives the pass height)."""
    cfg = env.cfg
    cx, cy = scene.TABLE_POS
    hx, hy = cfg.spawn_half_extent
    z_top = sweep_height(cfg)
    z_up = z_top + 0.12
    x1, x2, y0, y1 = cx - 0.5 * hx, cx + 0.5 * hx, cy - hy - 0.04, cy + hy + 0.04
    wp = np.array([[x1, y0, z_up], [x1, y0, z_top], [x1, y1, z_top], [x1, y1, z_up],
                   [x2, y1, z_up], [x2, y1, z_top], [x2, y0, z_top], [x2, y0, z_up]], np.float32)
    ends = np.array([0.14, 0.22, 0.50, 0.56, 0.64, 0.72, 0.98, 1.0]) * env.episode_length  # step of arrival

    def act(states, key):
        t = states.info["t"]
        target = jnp.asarray(wp)[jnp.minimum(jnp.searchsorted(jnp.asarray(ends), t, side="right"), len(wp) - 1)]
        grip = states.obs["observation"][:, :3]
        move = jnp.clip((target - grip) / cfg.action_scale, -1.0, 1.0)
        return jnp.concatenate([move, -jnp.ones_like(move[:, :1])], axis=1)  # fingers closed: a flat pusher

    return act


def demo_policy(env, train_cfg) -> Act | None:
    """What make_train's demonstrations play (--demo-envs, --dagger): the sweep, or None if the learner plays none."""
    return sweep_policy(env) if train_cfg.plays_demo else None


def scripted_policy(name: str, env) -> Act:
    """One of SCRIPTED by name."""
    if name not in SCRIPTED:
        raise ValueError(f"scripted policy must be one of {SCRIPTED}, got {name!r}")
    return {"random": random_policy, "noop": noop_policy, "sweep": sweep_policy}[name](env)


# ---------------------------------------------------------------------------------- episodes
def run_episode(env, act: Act, key: jax.Array, n: int, on_step=None, steps: int | None = None, start_count=None):
    """n episodes from fresh scenes (keys from ``key``): returns (start states, end states).

    With ``on_step(t, states)``, NOT a pure jittable function: a host loop over the steps (a jitted vmapped
    step each), so that on_step can render; t = 0 is the reset state. Without it, one compiled program
    (``rollout``). The episode runs its full length even if an env blows up (``info['blowup']`` says so).
    ``start_count`` seeds the start's count as in ``rollout``.
    """
    if on_step is None:
        return rollout(env, act, key, n, steps, start_count=start_count)[:2]
    k_reset, k_steps = jax.random.split(key)
    states = _compiled_reset(env)(k_reset, n)
    if start_count is not None:
        states = _compiled_set_contours(env)(states, jnp.asarray(start_count(states), jnp.float32))
    step = jax.jit(lambda s, k: jax.vmap(env.step)(s, act(s, k)))
    start = states
    if on_step is not None:
        on_step(0, states)
    for t, k in enumerate(jax.random.split(k_steps, steps or env.episode_length), start=1):
        states = step(states, k)
        if on_step is not None:
            on_step(t, states)
    return start, states


def rollout(env, act: Act, key: jax.Array, n: int, steps: int | None = None, record=None, start_count=None):
    """run_episode's episodes (the same keys, so the same scenes) as one jitted scan over the steps: returns
    (start states, end states, trace), the trace being ``record(states)`` after every step stacked time-major
    (None without ``record``). One compile per (env, act's function, steps, record) and batch size: the leaves of
    an ``act`` that is a ``jax.tree_util.Partial`` (a trained policy's parameters, Policy.mean) are arguments.

    ``start_count(start states) -> (n,) counts``, a host function (a render and a count), writes its count into
    the reset states (``env.set_contours``) before the first step: the episode begins as a measured training
    episode began (``--count-every episode``, the perception loop), with the count in the policy's observation.
    The scenes and the step keys are the same as without it."""
    steps = steps or env.episode_length
    act = act if isinstance(act, jax.tree_util.Partial) else jax.tree_util.Partial(act)
    if start_count is None:
        return _compiled_rollout(env, steps, record)(key, act, n)
    k_reset, k_steps = jax.random.split(key)
    start = _compiled_reset(env)(k_reset, n)
    start = _compiled_set_contours(env)(start, jnp.asarray(start_count(start), jnp.float32))
    return (start, *_compiled_scan(env, steps, record)(act, start, k_steps))


def _resets(env, key, n):
    return jax.vmap(env.reset)(jax.random.split(key, n))


def _scan(env, steps: int, record, act: Act, start, key):
    def body(states, k):
        states = jax.vmap(env.step)(states, act(states, k))
        return states, None if record is None else record(states)
    return jax.lax.scan(body, start, jax.random.split(key, steps))


@functools.lru_cache(maxsize=8)
def _compiled_rollout(env, steps: int, record):
    def run(key, act, n):
        k_reset, k_steps = jax.random.split(key)
        start = _resets(env, k_reset, n)
        return (start, *_scan(env, steps, record, act, start, k_steps))
    return jax.jit(run, static_argnums=2)


@functools.lru_cache(maxsize=8)
def _compiled_reset(env):
    return jax.jit(functools.partial(_resets, env), static_argnums=1)


@functools.lru_cache(maxsize=8)
def _compiled_set_contours(env):
    return jax.jit(jax.vmap(env.set_contours))


@functools.lru_cache(maxsize=8)
def _compiled_scan(env, steps: int, record):
    return jax.jit(functools.partial(_scan, env, steps, record))
