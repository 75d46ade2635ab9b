"""Functional Hindsight Experience Replay buffer (Andrychowicz et al. 2017; thesis §6.2.4, Algorithm 2).

Whole episodes are stored as fixed-shape device arrays with leading axes (episode, t): observations and
achieved goals have T+1 entries, desired goals, actions and the env's per-transition ``info`` have T.
Inserts are ``dynamic_update_slice`` writes into a ring. Goals are relabelled when a minibatch is sampled,
inside jit, and rewards are recomputed with the env's ``compute_reward(ag_{t+1}, g, info_t)``.

Relabelling strategies (HER §4.5; thesis §6.2.4), each applied to a fraction 1 − 1/(1 + replay_k) of the
batch (replay_k = 4: 80%):
- ``future``:  the achieved goal at t_f = t + 1 + ⌊u (T − t)⌋ ∈ [t+1, T], a state observed after t;
- ``episode``: the achieved goal at a uniform index in [0, T] of the same episode;
- ``random``:  the achieved goal at a uniform index of a uniformly drawn stored episode;
- ``final``:   the achieved goal at T, the episode's last state.

Safety: an episode that contains a blowup (``info['blowup']``) or any non-finite value is stored with its
non-finite entries replaced by zeros and ``valid`` false; invalid episodes are never sampled, neither as
transitions nor as ``random`` goal sources.
"""
from __future__ import annotations

from typing import Any, Callable, Literal

import flax.struct
import jax
import jax.numpy as jnp

Strategy = Literal["future", "episode", "random", "final"]
STRATEGIES = ("future", "episode", "random", "final")
RewardFn = Callable[[jax.Array, jax.Array, Any], jax.Array]


@flax.struct.dataclass
class Episodes:
    """A batch of E episodes of T steps."""
    obs: jax.Array   # (E, T+1, obs_size)
    ag: jax.Array    # (E, T+1, goal_size) achieved goals
    g: jax.Array     # (E, T, goal_size) desired goals
    u: jax.Array     # (E, T, action_size)
    info: Any        # pytree of (E, T, ...): the env's info after each step, for compute_reward

    @property
    def horizon(self) -> int:
        return self.u.shape[1]


@flax.struct.dataclass
class ReplayState:
    episodes: Episodes   # capacity C along axis 0
    valid: jax.Array     # (C,) bool: stored, finite and without blowup
    insert_at: jax.Array  # int32: next slot to write
    key: jax.Array       # sampling key


@flax.struct.dataclass
class Transitions:
    """A relabelled minibatch."""
    o: jax.Array
    o2: jax.Array
    ag: jax.Array
    ag2: jax.Array
    g: jax.Array
    u: jax.Array
    r: jax.Array
    w: jax.Array         # 1 for a sampled valid transition, 0 if the buffer held none
    relabelled: jax.Array


def init(capacity: int, example: Episodes, key: jax.Array) -> ReplayState:
    """An empty buffer of ``capacity`` episodes shaped like ``example`` (any leading episode count)."""
    episodes = jax.tree.map(lambda x: jnp.zeros((capacity, *x.shape[1:]), x.dtype), example)
    return ReplayState(episodes=episodes, valid=jnp.zeros((capacity,), bool),
                       insert_at=jnp.zeros((), jnp.int32), key=key)


def _finite(x: jax.Array) -> jax.Array:
    return jnp.isfinite(x) if jnp.issubdtype(x.dtype, jnp.inexact) else jnp.ones(x.shape, bool)


def episode_valid(episodes: Episodes, blowup: jax.Array) -> jax.Array:
    """(E,) true where no step blew up and every stored value is finite."""
    ok = ~jnp.any(blowup.reshape(blowup.shape[0], -1), axis=1)
    for leaf in jax.tree.leaves(episodes):
        ok &= jnp.all(_finite(leaf).reshape(leaf.shape[0], -1), axis=1)
    return ok


def sanitise(episodes: Episodes) -> Episodes:
    """Replace non-finite entries by zeros, so that they never enter the buffer arrays."""
    return jax.tree.map(lambda x: jnp.where(_finite(x), x, jnp.zeros_like(x)), episodes)


def insert(state: ReplayState, episodes: Episodes, blowup: jax.Array) -> ReplayState:
    """Write E new episodes at ``insert_at`` (the capacity must be a multiple of E), overwriting the oldest."""
    n, capacity = episodes.u.shape[0], state.valid.shape[0]
    if capacity % n:
        raise ValueError(f"replay capacity {capacity} must be a multiple of the {n} episodes inserted at once")
    valid = episode_valid(episodes, blowup)
    start = state.insert_at

    def write(buf, new):
        return jax.lax.dynamic_update_slice_in_dim(buf, new.astype(buf.dtype), start, axis=0)

    return state.replace(
        episodes=jax.tree.map(write, state.episodes, sanitise(episodes)),
        valid=write(state.valid, valid),
        insert_at=(start + n) % capacity)


def _pool_probs(valid: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Uniform probabilities over valid episodes (uniform over all if none) and whether any is valid."""
    n = valid.sum()
    p = jnp.where(n > 0, valid / jnp.maximum(n, 1), 1.0 / valid.shape[0])
    return p, n > 0


def future_index(t: jax.Array, u: jax.Array, horizon: int) -> jax.Array:
    """t + 1 + ⌊u (T − t)⌋ for u ∈ [0, 1): a uniform index in [t+1, T] (HER reference sampler)."""
    return jnp.minimum(t + 1 + jnp.floor(u * (horizon - t)).astype(t.dtype), horizon)


def goal_indices(key: jax.Array, t: jax.Array, horizon: int, strategy: Strategy,
                 pool_p: jax.Array, ep: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(episode, time) indices of the achieved goal that replaces the desired goal of transition (ep, t)."""
    k_u, k_ep = jax.random.split(key)
    u = jax.random.uniform(k_u, t.shape)
    if strategy == "future":
        t_g = future_index(t, u, horizon)
    elif strategy == "episode":
        t_g = jnp.floor(u * (horizon + 1)).astype(t.dtype)
    elif strategy == "random":
        t_g = jnp.floor(u * (horizon + 1)).astype(t.dtype)
        ep = jax.random.choice(k_ep, pool_p.shape[0], t.shape, p=pool_p)
    elif strategy == "final":
        t_g = jnp.full_like(t, horizon)
    else:
        raise ValueError(f"unknown HER strategy {strategy!r}; expected one of {STRATEGIES}")
    return ep, jnp.minimum(t_g, horizon)


def relabel(key: jax.Array, episodes: Episodes, ep: jax.Array, t: jax.Array, strategy: Strategy,
            her_p: float, pool_p: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Goals for transitions (ep, t): the stored desired goal, or w.p. her_p a relabelled achieved goal."""
    k_mask, k_idx = jax.random.split(key)
    relabelled = jax.random.uniform(k_mask, t.shape) < her_p
    g_ep, g_t = goal_indices(k_idx, t, episodes.horizon, strategy, pool_p, ep)
    g = jnp.where(relabelled[:, None], episodes.ag[g_ep, g_t], episodes.g[ep, t])
    return g, relabelled


def her_probability(replay_k: float) -> float:
    """Fraction of relabelled transitions: 1 − 1/(1 + k) (HER reference implementation)."""
    return 1.0 - 1.0 / (1.0 + replay_k)


def transitions_at(episodes: Episodes, ep: jax.Array, t: jax.Array, g: jax.Array,
                   reward_fn: RewardFn) -> dict:
    """Gather transitions (ep, t) with goal g; the reward is recomputed as r(ag_{t+1}, g, info_t)."""
    ag2 = episodes.ag[ep, t + 1]
    info = jax.tree.map(lambda x: x[ep, t], episodes.info)
    return dict(o=episodes.obs[ep, t], o2=episodes.obs[ep, t + 1], ag=episodes.ag[ep, t], ag2=ag2,
                g=g, u=episodes.u[ep, t], r=reward_fn(ag2, g, info).astype(jnp.float32))


def sample(state: ReplayState, batch_size: int, strategy: Strategy, replay_k: float,
           reward_fn: RewardFn) -> tuple[ReplayState, Transitions]:
    """Draw a relabelled minibatch of transitions uniformly from the valid stored episodes."""
    key, k_ep, k_t, k_her = jax.random.split(state.key, 4)
    pool_p, any_valid = _pool_probs(state.valid)
    horizon = state.episodes.horizon
    ep = jax.random.choice(k_ep, pool_p.shape[0], (batch_size,), p=pool_p)
    t = jax.random.randint(k_t, (batch_size,), 0, horizon)
    g, relabelled = relabel(k_her, state.episodes, ep, t, strategy, her_probability(replay_k), pool_p)
    batch = transitions_at(state.episodes, ep, t, g, reward_fn)
    w = (state.valid[ep] & any_valid).astype(jnp.float32)
    return state.replace(key=key), Transitions(**batch, w=w, relabelled=relabelled)


def relabel_all(key: jax.Array, episodes: Episodes, valid: jax.Array, strategy: Strategy,
                replay_k: float) -> jax.Array:
    """Relabelled goals for every transition of a fresh episode batch, (E, T, goal_size).

    The learner feeds these to the goal normaliser, so that it sees goals distributed as in training.
    """
    n, horizon = episodes.u.shape[:2]
    ep = jnp.repeat(jnp.arange(n), horizon)
    t = jnp.tile(jnp.arange(horizon), n)
    g, _ = relabel(key, episodes, ep, t, strategy, her_probability(replay_k), _pool_probs(valid)[0])
    return g.reshape(n, horizon, -1)
