"""The functional HER buffer on hand-worked episodes.

Every value encodes where it came from: the observation and achieved goal of episode e at time t are
10·e + t, the stored desired goal is −(e + 1) and info_t is 1000·e + t. So each sampled transition
says which (e, t) it is and which (e', t') its goal was taken from.
"""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_declutter import replay

T = 4  # horizon
E = 6  # episodes in the hand-worked buffer
B = 4096  # batch size for sampling statistics


def reward_fn(ag2, g, info):
    """−1 unless the next achieved goal equals the goal, plus info_t / 10⁴ to check info alignment."""
    return -(jnp.abs(ag2 - g)[..., 0] > 0.1).astype(jnp.float32) + info["k"] / 1e4


def _episodes(n, first=0):
    e = np.arange(first, first + n)[:, None]
    t1 = np.arange(T + 1)[None, :]
    code = (10.0 * e + t1)[..., None].astype(np.float32)          # (n, T+1, 1)
    return replay.Episodes(
        obs=jnp.asarray(code), ag=jnp.asarray(code),
        g=jnp.asarray(np.broadcast_to(-(e + 1.0)[..., None], (n, T, 1)).astype(np.float32)),
        u=jnp.asarray(np.broadcast_to(e[..., None] * 1.0, (n, T, 2)).astype(np.float32)),
        info={"k": jnp.asarray((1000.0 * e + t1[:, :T]).astype(np.float32)),
              "blowup": jnp.zeros((n, T), bool)})


def _buffer(capacity=E):
    eps = _episodes(E)
    state = replay.init(capacity, eps, jax.random.PRNGKey(0))
    return replay.insert(state, eps, eps.info["blowup"])


@functools.partial(jax.jit, static_argnames=("strategy", "k", "batch"))
def _sample(state, strategy, k=4, batch=B):
    return replay.sample(state, batch, strategy, k, reward_fn)


def _decode(tr):
    o = np.asarray(tr.o[:, 0]).round().astype(int)
    g = np.asarray(tr.g[:, 0])
    return o // 10, o % 10, g


def test_future_index_hand_examples():
    t = jnp.array([0, 0, 0, 2, 2, 3, 3])
    u = jnp.array([0.0, 0.5, 0.9999, 0.0, 0.5, 0.0, 0.9999])
    np.testing.assert_array_equal(replay.future_index(t, u, 4), [1, 3, 4, 3, 4, 4, 4])


@pytest.mark.parametrize("strategy", replay.STRATEGIES)
def test_relabelled_goal_indices_respect_strategy(strategy):
    _, tr = _sample(_buffer(), strategy)
    e, t, g = _decode(tr)
    assert np.all((0 <= t) & (t < T)) and np.all((0 <= e) & (e < E))
    rel = np.asarray(tr.relabelled)
    # non-relabelled transitions keep the stored desired goal −(e + 1)
    np.testing.assert_array_equal(g[~rel], -(e[~rel] + 1.0))
    ge, gt = (g[rel].round().astype(int) // 10, g[rel].round().astype(int) % 10)
    assert np.all(g[rel] >= 0)
    if strategy == "future":
        assert np.all(ge == e[rel]) and np.all((gt >= t[rel] + 1) & (gt <= T))
        for t0 in range(T):  # every later state is reachable: uniform over [t+1, T]
            assert set(gt[t[rel] == t0]) == set(range(t0 + 1, T + 1))
    elif strategy == "episode":
        assert np.all(ge == e[rel]) and set(gt) == set(range(T + 1))
        assert np.any(gt < t[rel])  # may come from the past
    elif strategy == "random":
        assert set(gt) == set(range(T + 1)) and set(ge) == set(range(E))
        assert np.mean(ge != e[rel]) > 0.7  # mostly other episodes
    elif strategy == "final":
        assert np.all(ge == e[rel]) and np.all(gt == T)


def test_a_traced_strategy_index_draws_as_the_named_strategy():
    """The runs of one program that differ in the HER strategy (variants.py) pass its index, traced: each index
    draws what its name draws, from the same key."""
    key, t = jax.random.PRNGKey(3), jnp.arange(B) % T
    pool = jnp.full(E, 1.0 / E)
    ep = jnp.arange(B) % E
    by_index = jax.jit(lambda i: replay.goal_indices(key, t, T, i, pool, ep))
    for i, name in enumerate(replay.STRATEGIES):
        want = replay.goal_indices(key, t, T, name, pool, ep)
        for a, b in zip(by_index(jnp.int32(i)), want):
            np.testing.assert_array_equal(a, b)
    assert not np.array_equal(by_index(jnp.int32(0))[1], by_index(jnp.int32(3))[1])  # future is not final


@pytest.mark.parametrize("k,frac", [(4, 0.8), (1, 0.5), (0, 0.0)])
def test_replay_k_fraction(k, frac):
    _, tr = _sample(_buffer(), "future", k=k)
    assert abs(float(tr.relabelled.mean()) - frac) < 0.03


def test_transitions_and_recomputed_rewards():
    _, tr = _sample(_buffer(), "future")
    e, t, g = _decode(tr)
    np.testing.assert_array_equal(tr.o2[:, 0], 10 * e + t + 1)
    np.testing.assert_array_equal(tr.ag[:, 0], 10 * e + t)
    np.testing.assert_array_equal(tr.ag2[:, 0], 10 * e + t + 1)
    np.testing.assert_array_equal(tr.u[:, 0], e)
    ag2 = 10 * e + t + 1
    expected = np.where(np.abs(ag2 - g) > 0.1, -1.0, 0.0) + (1000 * e + t) / 1e4
    np.testing.assert_allclose(tr.r, expected, rtol=1e-6)
    # the future goal t' = t+1 gives success (reward 0 + info term): it must occur
    hit = np.asarray(tr.relabelled) & (g == ag2)
    assert hit.sum() > 100 and np.allclose(np.asarray(tr.r)[hit], ((1000 * e + t) / 1e4)[hit])
    np.testing.assert_array_equal(tr.w, 1.0)


def test_sample_advances_key():
    s0 = _buffer()
    s1, a = _sample(s0, "future")
    _, b = _sample(s1, "future")
    _, a2 = _sample(s0, "future")
    np.testing.assert_array_equal(a.o, a2.o)  # same state, same batch
    assert not np.array_equal(a.o, b.o)


def test_ring_buffer_overwrites_oldest():
    state = replay.init(4, _episodes(2), jax.random.PRNGKey(0))
    for first in (0, 2, 4):
        eps = _episodes(2, first)
        state = replay.insert(state, eps, eps.info["blowup"])
    # slots 0, 1 now hold episodes 4, 5; slots 2, 3 hold 2, 3
    np.testing.assert_array_equal(state.episodes.obs[:, 0, 0], [40, 50, 20, 30])
    assert int(state.insert_at) == 2 and bool(state.valid.all())
    with pytest.raises(ValueError, match="multiple"):
        replay.insert(replay.init(5, _episodes(2), jax.random.PRNGKey(0)), _episodes(2), jnp.zeros((2, T), bool))


def test_blowups_and_non_finite_never_stored_or_sampled():
    eps = _episodes(E)
    blowup = eps.info["blowup"].at[1, 2].set(True)               # episode 1 blew up
    obs = eps.obs.at[2, 3, 0].set(jnp.nan)                          # episode 2 has a NaN observation
    info = {**eps.info, "k": eps.info["k"].at[3, 1].set(jnp.inf)}   # episode 3 a non-finite info entry
    eps = eps.replace(obs=obs, info={**info, "blowup": blowup})
    state = replay.insert(replay.init(E, eps, jax.random.PRNGKey(0)), eps, blowup)
    np.testing.assert_array_equal(state.valid, [True, False, False, False, True, True])
    for leaf in jax.tree.leaves(state.episodes):
        assert np.all(np.isfinite(np.asarray(leaf, np.float64)))
    assert float(state.episodes.obs[2, 3, 0]) == 0.0 and float(state.episodes.info["k"][3, 1]) == 0.0
    for strategy in replay.STRATEGIES:
        _, tr = _sample(state, strategy)
        e, _, g = _decode(tr)
        assert set(e) == {0, 4, 5}
        rel = np.asarray(tr.relabelled)
        assert set(g[rel].round().astype(int) // 10) <= {0, 4, 5}   # nor as goal sources ("random")
        assert np.all(np.isfinite(tr.r)) and np.all(tr.w == 1.0)


def test_empty_or_all_invalid_buffer_gives_zero_weights():
    eps = _episodes(2)
    state = replay.init(4, eps, jax.random.PRNGKey(0))
    _, tr = replay.sample(state, 8, "future", 4, reward_fn)
    np.testing.assert_array_equal(tr.w, 0.0)
    state = replay.insert(state, eps, jnp.ones((2, T), bool))
    _, tr = replay.sample(state, 8, "future", 4, reward_fn)
    np.testing.assert_array_equal(tr.w, 0.0)


def test_relabel_all_for_the_normaliser():
    eps = _episodes(3)
    g = replay.relabel_all(jax.random.PRNGKey(1), eps, jnp.ones(3, bool), "future", 4)
    assert g.shape == (3, T, 1)
    g = np.asarray(g[..., 0])
    e, t = np.meshgrid(np.arange(3), np.arange(T), indexing="ij")
    rel = g >= 0
    np.testing.assert_array_equal(g[~rel], -(e[~rel] + 1.0))
    code = g[rel].round().astype(int)
    assert np.all(code // 10 == e[rel]) and np.all((code % 10 > t[rel]) & (code % 10 <= T))


def test_demo_fraction_draws_its_rows_from_the_demo_episodes():
    # Episodes 2, 4 and 5 are demos, and 5 blew up: the demo rows come from episodes 2 and 4, the other rows from
    # the valid episodes {0, 1, 2, 3, 4}, uniformly. With a 2-shard layout the flags are read at the physical slots.
    eps = _episodes(E)
    demo = np.zeros((E, T), np.float32)
    demo[[2, 4, 5]] = 1.0
    blowup = eps.info["blowup"].at[5, 0].set(True)
    eps = eps.replace(info={**eps.info, "demo": jnp.asarray(demo), "blowup": blowup})
    n_demo = replay.demo_count(B, 0.25)
    assert n_demo == 1024
    for layout in (replay.FLAT, replay.Layout(shards=2, insert_size=E)):
        # capacity 2E: under the 2-shard layout logical episode 4 sits in slot 7, so a flat read would miss it
        state = replay.insert(replay.init(2 * E, eps, jax.random.PRNGKey(0)), eps, blowup, layout)
        _, tr = jax.jit(lambda s: replay.sample(s, B, "future", 4, reward_fn, layout, 0.25))(state)
        e, _, _ = _decode(tr)
        assert set(e[:n_demo]) == {2, 4} and abs(np.mean(e[:n_demo] == 2) - 0.5) < 0.05
        assert np.all(np.asarray(tr.demo)[:n_demo] == 1.0)
        counts = np.bincount(e[n_demo:], minlength=E)
        assert counts[5] == 0 and np.all(np.abs(counts[:5] / (B - n_demo) - 0.2) < 0.03), counts
        np.testing.assert_array_equal(tr.w, 1.0)
    # No demo stored yet: the demo rows weigh nothing, the others as before.
    plain = eps.replace(info={**eps.info, "demo": jnp.zeros((E, T))})
    state = replay.insert(replay.init(E, plain, jax.random.PRNGKey(0)), plain, blowup)
    _, tr = replay.sample(state, 8, "future", 4, reward_fn, replay.FLAT, 0.5)
    np.testing.assert_array_equal(tr.w, [0, 0, 0, 0, 1, 1, 1, 1])
