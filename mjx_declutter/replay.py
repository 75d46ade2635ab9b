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

Sharding (sharding.py, docs/sharding.md): ``valid`` and ``insert_at`` count in insertion order, the *logical*
episode index. The episode arrays may be split over D devices; a ``Layout`` then stores each device's envs in
that device's block of the episode axis, so that inserts never cross devices, and maps logical indices to
those slots when sampling. With D = 1 the two orders coincide.

Safety: an episode that contains a blowup (``info['blowup']``) or any non-finite value is stored with its
non-finite entries replaced by zeros and ``valid`` false; invalid episodes are never sampled, neither as
transitions nor as ``random`` goal sources.
"""
from __future__ import annotations

from typing import Any, Callable, Literal, NamedTuple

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


class Layout(NamedTuple):
    """Where the episode with logical index l = j·n + e (insert j, env e) sits on the episode axis.

    The axis is cut in ``shards`` equal blocks, one per device; the n = ``insert_size`` envs of an insert are
    cut the same way, and env e = d·(n/D) + r of insert j goes to slot d·(C/D) + j·(n/D) + r, inside the block
    of the device that stepped it. ``Layout()`` (one shard) is plain insertion order.
    """
    shards: int = 1
    insert_size: int = 1

    def physical(self, ep: jax.Array, capacity: int) -> jax.Array:
        """Slots of logical episode indices."""
        if self.shards == 1:
            return ep
        per = self.insert_size // self.shards
        j, e = ep // self.insert_size, ep % self.insert_size
        return (e // per) * (capacity // self.shards) + j * per + e % per

    def to_logical(self, x: jax.Array) -> jax.Array:
        """An episode-axis array in this layout, reordered to insertion order: (D, k, n/D) -> (k, D, n/D)."""
        d, per = self.shards, self.insert_size // self.shards
        return x.reshape(d, -1, per, *x.shape[1:]).swapaxes(0, 1).reshape(x.shape)

    def from_logical(self, x: jax.Array) -> jax.Array:
        d, per = self.shards, self.insert_size // self.shards
        return x.reshape(-1, d, per, *x.shape[1:]).swapaxes(0, 1).reshape(x.shape)


FLAT = Layout()


def relayout(state: "ReplayState", src: Layout, dst: Layout) -> "ReplayState":
    """The buffer with its episode arrays moved from layout ``src`` to ``dst`` (a checkpoint of another device
    count); ``valid`` and ``insert_at`` are logical and stay."""
    if src == dst:
        return state
    move = lambda x: dst.from_logical(src.to_logical(x))
    return state.replace(episodes=jax.tree.map(move, state.episodes))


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
    demo: jax.Array      # 1 for a transition of a stored demonstration (info["demo"]), else 0
    label: jax.Array     # the demonstration's action: info["label"] where stored (DAgger labels), else u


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


def insert(state: ReplayState, episodes: Episodes, blowup: jax.Array, layout: Layout = FLAT) -> ReplayState:
    """Write E new episodes at ``insert_at`` (the capacity must be a multiple of E), overwriting the oldest.

    With ``layout.shards`` = D the write is D block-local writes of E/D episodes at slot insert_at/D of each block.
    """
    n, capacity = episodes.u.shape[0], state.valid.shape[0]
    if capacity % n:
        raise ValueError(f"replay capacity {capacity} must be a multiple of the {n} episodes inserted at once")
    if n % layout.shards or (layout.shards > 1 and layout.insert_size != n):
        raise ValueError(f"layout {layout} does not fit inserts of {n} episodes")
    valid = episode_valid(episodes, blowup)
    start = state.insert_at

    def write(buf, new):
        return jax.lax.dynamic_update_slice_in_dim(buf, new.astype(buf.dtype), start, axis=0)

    def write_blocks(buf, new):
        if layout.shards == 1:
            return write(buf, new)
        blocks = buf.reshape(layout.shards, -1, *buf.shape[1:])  # (D, C/D, …): one block per device
        new = new.astype(buf.dtype).reshape(layout.shards, -1, *new.shape[1:])
        return jax.lax.dynamic_update_slice_in_dim(blocks, new, start // layout.shards, axis=1).reshape(buf.shape)

    return state.replace(
        episodes=jax.tree.map(write_blocks, state.episodes, sanitise(episodes)),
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


def goal_indices(key: jax.Array, t: jax.Array, horizon: int, strategy: Strategy | jax.Array,
                 pool_p: jax.Array, ep: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(episode, time) indices of the achieved goal that replaces the desired goal of transition (ep, t).

    ``strategy`` is a name, or a traced index into STRATEGIES (the runs of one program that differ in it:
    variants.py), which draws every strategy's indices and keeps that one's."""
    k_u, k_ep = jax.random.split(key)
    u = jax.random.uniform(k_u, t.shape)
    anywhere = jnp.floor(u * (horizon + 1)).astype(t.dtype)
    draws = {"future": lambda: (ep, future_index(t, u, horizon)),
             "episode": lambda: (ep, anywhere),
             "random": lambda: (jax.random.choice(k_ep, pool_p.shape[0], t.shape, p=pool_p), anywhere),
             "final": lambda: (ep, jnp.full_like(t, horizon))}
    if isinstance(strategy, str):
        if strategy not in draws:
            raise ValueError(f"unknown HER strategy {strategy!r}; expected one of {STRATEGIES}")
        g_ep, t_g = draws[strategy]()
    else:
        g_ep, t_g = jax.tree.map(lambda *x: jnp.stack(x)[strategy], *(draws[s]() for s in STRATEGIES))
    return g_ep, jnp.minimum(t_g, horizon)


def relabel(key: jax.Array, episodes: Episodes, ep: jax.Array, t: jax.Array, strategy: Strategy | jax.Array,
            her_p: float, pool_p: jax.Array, layout: Layout = FLAT) -> tuple[jax.Array, jax.Array]:
    """Goals for transitions (ep, t): the stored desired goal, or w.p. her_p a relabelled achieved goal.

    Episode indices are logical; ``layout`` maps them to slots of ``episodes``."""
    k_mask, k_idx = jax.random.split(key)
    relabelled = jax.random.uniform(k_mask, t.shape) < her_p
    g_ep, g_t = goal_indices(k_idx, t, episodes.horizon, strategy, pool_p, ep)
    slot = lambda i: layout.physical(i, pool_p.shape[0])
    g = jnp.where(relabelled[:, None], episodes.ag[slot(g_ep), g_t], episodes.g[slot(ep), t])
    return g, relabelled


def her_probability(replay_k: float) -> float:
    """Fraction of relabelled transitions: 1 − 1/(1 + k) (HER reference implementation)."""
    return 1.0 - 1.0 / (1.0 + replay_k)


def transitions_at(episodes: Episodes, ep: jax.Array, t: jax.Array, g: jax.Array,
                   reward_fn: RewardFn) -> dict:
    """Gather transitions (ep, t) with goal g; the reward is recomputed as r(ag_{t+1}, g, info_t)."""
    ag2 = episodes.ag[ep, t + 1]
    info = jax.tree.map(lambda x: x[ep, t], episodes.info)
    u = episodes.u[ep, t]
    extra = info if isinstance(info, dict) else {}
    return dict(o=episodes.obs[ep, t], o2=episodes.obs[ep, t + 1], ag=episodes.ag[ep, t], ag2=ag2,
                g=g, u=u, r=reward_fn(ag2, g, info).astype(jnp.float32),
                demo=jnp.asarray(extra.get("demo", jnp.zeros(t.shape)), jnp.float32), label=extra.get("label", u))


def demo_count(batch_size: int, demo_fraction: float) -> int:
    """Rows of a minibatch drawn from the demo episodes (``sample``'s first rows)."""
    return int(round(batch_size * demo_fraction))


def sample(state: ReplayState, batch_size: int, strategy: Strategy, replay_k: float,
           reward_fn: RewardFn, layout: Layout = FLAT, demo_fraction: float = 0.0) -> tuple[ReplayState, Transitions]:
    """Draw a relabelled minibatch of transitions uniformly from the valid stored episodes.

    With ``demo_fraction`` > 0 the first ``demo_count`` rows are drawn uniformly from the valid episodes flagged
    ``info['demo']``, the rest from all valid episodes; demo rows weigh 0 while no demo is stored. The draws are
    of logical indices, so a batch does not depend on ``layout`` (nor on the device count)."""
    key, k_ep, k_t, k_her, k_demo = jax.random.split(state.key, 5)
    pool_p, any_valid = _pool_probs(state.valid)
    capacity, horizon = pool_p.shape[0], state.episodes.horizon
    ep = jax.random.choice(k_ep, capacity, (batch_size,), p=pool_p)
    w = (state.valid[ep] & any_valid).astype(jnp.float32)
    n_demo = demo_count(batch_size, demo_fraction)
    if n_demo:
        flagged = state.episodes.info["demo"][layout.physical(jnp.arange(capacity), capacity), 0] > 0
        demo_p, any_demo = _pool_probs(state.valid & flagged)
        ep_demo = jax.random.choice(k_demo, capacity, (n_demo,), p=demo_p)
        ep = ep.at[:n_demo].set(ep_demo)
        w = w.at[:n_demo].set((state.valid[ep_demo] & flagged[ep_demo] & any_demo).astype(jnp.float32))
    t = jax.random.randint(k_t, (batch_size,), 0, horizon)
    g, relabelled = relabel(k_her, state.episodes, ep, t, strategy, her_probability(replay_k), pool_p, layout)
    batch = transitions_at(state.episodes, layout.physical(ep, capacity), t, g, reward_fn)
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
