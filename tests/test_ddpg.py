"""DDPG+HER learner: losses on hand examples, the normaliser, jit equivalence, tracing, and learning on a toy
goal env (a point mass reaching a goal, written in jnp here so that these tests run in seconds)."""
import dataclasses

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_declutter import ddpg_her
from mjx_declutter.ddpg_her import TrainConfig, make_losses, make_train, target_clip_range
from mjx_declutter.networks import Normaliser


@flax.struct.dataclass
class ToyState:
    data: jax.Array
    obs: dict
    reward: jax.Array
    done: jax.Array
    metrics: dict
    info: dict


class PointReach:
    """2-D point mass; reward −1 until within 0.1 of the goal. ``blowup_every`` > 0 makes every k-th
    episode (by reset key) explode at t = 3: NaN state and the blowup flag, like a diverged simulation."""
    obs_size, goal_size, action_size, episode_length = 4, 2, 4, 10
    reward_range = (-1.0, 0.0)

    def __init__(self, blowup_every=0):
        self.blowup_every = blowup_every

    def _obs(self, pos, goal):
        return {"observation": jnp.concatenate([pos, goal - pos]), "achieved_goal": pos, "desired_goal": goal}

    def reset(self, key):
        k1, k2, k3 = jax.random.split(key, 3)
        pos = jax.random.uniform(k1, (2,), minval=-1, maxval=1)
        goal = jax.random.uniform(k2, (2,), minval=-1, maxval=1)
        doomed = (jax.random.randint(k3, (), 0, max(self.blowup_every, 1)) == 0) & (self.blowup_every > 0)
        info = {"blowup": jnp.zeros((), bool), "t": jnp.zeros((), jnp.int32), "doomed": doomed}
        return ToyState(pos, self._obs(pos, goal), jnp.zeros(()), jnp.zeros(()), {"dist": jnp.zeros(())}, info)

    def step(self, s, a):
        goal = s.obs["desired_goal"]
        t = s.info["t"] + 1
        blowup = s.info["doomed"] & (t >= 3)
        pos = jnp.clip(s.data + 0.3 * a[:2], -1.5, 1.5)
        pos = jnp.where(blowup, jnp.nan, pos)
        r = self.compute_reward(pos, goal, None)
        info = {**s.info, "t": t, "blowup": blowup}
        return ToyState(pos, self._obs(pos, goal), r, s.done, {"dist": jnp.linalg.norm(pos - goal)}, info)

    def compute_reward(self, ag, g, info):
        return -(jnp.linalg.norm(ag - g, axis=-1) > 0.1).astype(jnp.float32)

    def is_success(self, ag, g):
        return jnp.linalg.norm(ag - g, axis=-1) <= 0.1


TINY = TrainConfig(num_envs=8, n_cycles=10, n_batches=10, batch_size=64, layers=2, hidden=64,
                   buffer_size=4000, epochs=20)


# ------------------------------------------------------------------ losses on a hand example
def _hand_nets():
    """pi(og) = a·og₀ (one action); q(og, u) = w·og + c·u. Noise arguments are ignored."""
    pi = lambda p, noise, og: p["a"] * og[..., :1]
    q = lambda p, noise, og, u: og @ p["w"] + p["c"] * u[..., 0]
    return pi, q


HAND_BATCH = {
    "og": jnp.array([[1.0, 2.0], [0.5, -1.0]]), "og2": jnp.array([[2.0, 0.0], [-1.0, 1.0]]),
    "u": jnp.array([[0.5], [-1.0]]), "r": jnp.array([-1.0, 0.0]), "w": jnp.array([1.0, 1.0])}
NOISE = {"actor": None, "target_actor": None, "critic": None, "target_critic": None}
CRITIC = {"w": jnp.array([0.5, -0.25]), "c": jnp.array(2.0)}
T_ACTOR = {"a": jnp.array(0.5)}
T_CRITIC = {"w": jnp.array([1.0, 1.0]), "c": jnp.array(1.0)}


def test_critic_loss_hand_example():
    pi, q = _hand_nets()
    # target actor: u2 = 0.5·og2₀ = [1.0, −0.5]; Q'(og2, u2) = [2+0+1, −1+1−0.5] = [3, −0.5]
    # y = r + 0.5·Q' = [0.5, −0.25]; clipped to [−2, 0]: [0, −0.25]
    # Q(og, u) = [0.5−0.5+1, 0.25+0.25−2] = [1, −1.5]; loss = ((0−1)² + (−0.25+1.5)²)/2 = 1.28125
    critic_loss, _ = make_losses(pi, q, gamma=0.5, clip_range=(-2.0, 0.0), action_l2=1.0, max_u=1.0)
    loss, aux = critic_loss(CRITIC, T_ACTOR, T_CRITIC, HAND_BATCH, NOISE)
    np.testing.assert_allclose(loss, 1.28125, rtol=1e-6)
    np.testing.assert_allclose(aux["target_mean"], -0.125, rtol=1e-6)
    np.testing.assert_allclose(aux["q_mean"], -0.25, rtol=1e-6)
    # without the clip: y = [0.5, −0.25]; loss = (0.25 + 1.5625)/2
    critic_off, _ = make_losses(pi, q, 0.5, (-jnp.inf, jnp.inf), 1.0, 1.0)
    np.testing.assert_allclose(critic_off(CRITIC, T_ACTOR, T_CRITIC, HAND_BATCH, NOISE)[0], 0.90625, rtol=1e-6)
    # gradient: only through Q(og, u) (the target is a constant): dL/dw = mean(2(Q−y)·og)
    g = jax.grad(lambda p: critic_loss(p, T_ACTOR, T_CRITIC, HAND_BATCH, NOISE)[0])(CRITIC)
    resid = np.array([1.0, -1.25])
    np.testing.assert_allclose(g["w"], (2 * resid[:, None] * np.asarray(HAND_BATCH["og"])).mean(0), rtol=1e-6)
    np.testing.assert_allclose(g["c"], (2 * resid * np.array([0.5, -1.0])).mean(), rtol=1e-6)
    # weights: a zero-weight row is ignored
    w_batch = {**HAND_BATCH, "w": jnp.array([1.0, 0.0])}
    np.testing.assert_allclose(critic_loss(CRITIC, T_ACTOR, T_CRITIC, w_batch, NOISE)[0], 1.0, rtol=1e-6)


def test_actor_loss_hand_example():
    pi, q = _hand_nets()
    _, actor_loss = make_losses(pi, q, 0.5, (-2.0, 0.0), action_l2=1.0, max_u=2.0)
    actor = {"a": jnp.array(2.0)}
    # u = 2·og₀ = [2, 1]; Q(og, u) = [0.5−0.5+4, 0.25+0.25+2] = [4, 2.5]
    # loss = −mean Q + 1.0·mean((u/2)²) = −3.25 + (1 + 0.25)/2 = −2.625
    loss, _ = actor_loss(actor, CRITIC, HAND_BATCH, NOISE)
    np.testing.assert_allclose(loss, -2.625, rtol=1e-6)
    # d/da = −mean(c·og₀) + action_l2·mean(2·a·og₀²/max_u²)
    g = jax.grad(lambda p: actor_loss(p, CRITIC, HAND_BATCH, NOISE)[0])(actor)
    og0 = np.array([1.0, 0.5])
    expected = -np.mean(2.0 * og0) + np.mean(2 * 2.0 * og0 ** 2 / 4.0)
    np.testing.assert_allclose(g["a"], expected, rtol=1e-6)


def test_target_clip_modes():
    gamma = 0.98
    neg = (-1 / (1 - gamma), 0.0)
    cfg = TrainConfig()
    np.testing.assert_allclose(target_clip_range(cfg, PointReach(), gamma), neg)  # from reward_range
    task = lambda t: type("E", (), {"cfg": type("C", (), {"task": t})()})()
    np.testing.assert_allclose(target_clip_range(cfg, task("push"), gamma), neg)
    assert target_clip_range(cfg, task("declutter"), gamma) == (-np.inf, np.inf)
    off = dataclasses.replace(cfg, target_clip="off")
    assert target_clip_range(off, PointReach(), gamma) == (-np.inf, np.inf)
    negative = dataclasses.replace(cfg, target_clip="negative")
    np.testing.assert_allclose(target_clip_range(negative, task("declutter"), gamma), neg)


# ------------------------------------------------------------------ normaliser
def test_normaliser_matches_numpy_and_masks():
    rng = np.random.default_rng(0)
    batches = [rng.normal(3.0, 2.0, (50, 3)).astype(np.float32) for _ in range(4)]
    masks = [rng.random(50) < 0.7 for _ in range(4)]
    batches[1][5] = np.nan                         # non-finite rows never count, masked or not
    masks[1][5] = True
    batches[2][masks[2] == 0] = 1e9                # masked-out rows are ignored whatever they hold
    norm = Normaliser.create(3)
    for x, m in zip(batches, masks):
        norm = norm.update(jnp.asarray(x), jnp.asarray(m))
    rows = np.concatenate([x[m & np.isfinite(x).all(1)] for x, m in zip(batches, masks)])
    assert float(norm.count) == len(rows)
    np.testing.assert_allclose(norm.mean, rows.mean(0), rtol=1e-5)
    np.testing.assert_allclose(norm.std(0.01), rows.std(0), rtol=1e-4)
    x = jnp.array([[3.0, 3.0, 1e6]])
    out = norm.normalise(x, eps=0.01, clip=5.0)
    np.testing.assert_allclose(out[0, :2], (3.0 - rows.mean(0)[:2]) / rows.std(0)[:2], rtol=1e-4)
    assert float(out[0, 2]) == 5.0
    # fresh normaliser: std floors at eps
    np.testing.assert_allclose(Normaliser.create(2).std(0.01), [0.01, 0.01])


# ------------------------------------------------------------------ compiled learner on the toy env
@pytest.fixture(scope="module")
def trained():
    """One trainer, one run of TINY.epochs epochs, metrics per epoch."""
    trainer = make_train(PointReach(), TINY)
    ts = trainer.init(jax.random.PRNGKey(0))
    history = []
    for _ in range(TINY.epochs):
        ts, metrics = trainer.epoch(ts)
        history.append(jax.device_get(metrics))
    return trainer, ts, history


def test_epoch_traced_once_and_counters(trained):
    trainer, ts, history = trained
    assert trainer.trace_counts["epoch"] == 1 and trainer.trace_counts["evaluate"] == 0
    n = TINY.epochs
    assert int(ts.epoch) == n
    assert int(ts.env_steps) == n * TINY.n_cycles * TINY.num_envs * PointReach.episode_length
    assert int(ts.updates) == n * TINY.n_cycles * TINY.n_batches
    assert trainer.capacity == 400 and int(ts.replay.valid.sum()) == 400  # 4000 transitions / T=10, full


def test_toy_reach_learns(trained):
    _, _, history = trained
    assert history[0]["success_rate"] < 0.5
    assert max(h["success_rate"] for h in history[-5:]) >= 0.9
    assert history[-1]["q_mean"] < 0 and history[-1]["q_mean"] > -1 / (1 - (1 - 1 / 10))


def test_update_jit_equals_no_jit(trained):
    trainer, ts, _ = trained
    jitted, m_jit = jax.jit(trainer.update)(ts)
    with jax.disable_jit():
        eager, m_eager = trainer.update(ts)
    for a, b in zip(jax.tree.leaves((jitted.actor_params, jitted.critic_params, jitted.replay.key)),
                    jax.tree.leaves((eager.actor_params, eager.critic_params, eager.replay.key))):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(m_jit["critic_loss"], m_eager["critic_loss"], rtol=1e-4)
    assert not np.array_equal(jitted.noise_key, ts.noise_key)      # noise resampled after every update
    assert not np.allclose(jax.tree.leaves(jitted.actor_params)[0], jax.tree.leaves(ts.actor_params)[0])


@pytest.mark.parametrize("noise", ["noisy-independent", "noisy-factorised"])
def test_noisynet_learns_and_evaluates_without_noise(noise):
    cfg = dataclasses.replace(TINY, noise=noise)
    trainer = make_train(PointReach(), cfg)
    ts = trainer.init(jax.random.PRNGKey(1))
    sigma0 = jax.device_get(ts.actor_params["MLP_0"]["NoisyDense_0"]["sigma_w"])
    best = 0.0
    for _ in range(cfg.epochs):
        ts, metrics = trainer.epoch(ts)
        best = max(best, float(metrics["success_rate"]))
    assert best >= 0.9
    assert not np.allclose(ts.actor_params["MLP_0"]["NoisyDense_0"]["sigma_w"], sigma0)  # σ is learned
    # evaluation uses the mean network: independent of the NoisyNet key
    a = trainer.evaluate(ts)
    b = trainer.evaluate(ts.replace(noise_key=jax.random.PRNGKey(99)))
    np.testing.assert_array_equal(a["return"], b["return"])
    np.testing.assert_allclose(a["success_rate"], metrics["success_rate"], atol=0.5)  # same policy, other goals


class FrozenPoint(PointReach):
    """Actions have no effect, so the observation stays constant over an episode."""

    def step(self, s, a):
        return super().step(s, 0.0 * a)


@pytest.mark.parametrize("noise", ["noisy-independent", "gaussian"])
def test_noisynet_noise_fixed_while_acting(noise):
    """§6.2.3: between optimisation steps the agent acts with one fixed draw of the noisy weights."""
    cfg = dataclasses.replace(TINY, noise=noise, n_cycles=2, n_batches=3)
    trainer = make_train(FrozenPoint(), cfg)
    ts, _ = trainer.epoch(trainer.init(jax.random.PRNGKey(3)))
    u = np.asarray(ts.replay.episodes.u[:cfg.n_cycles * cfg.num_envs])   # (episodes, T, action)
    same_over_t = np.all(np.abs(u - u[:, :1]) < 1e-6, axis=(1, 2))
    if noise == "gaussian":
        assert not same_over_t.any()          # action noise changes every step
    else:
        assert same_over_t.all()              # constant obs + fixed ε: the same action all episode
        first, second = u[:cfg.num_envs, 0], u[cfg.num_envs:, 0]
        assert np.unique(first.round(5), axis=0).shape[0] == cfg.num_envs  # one ε per env
        assert not np.allclose(first, second)  # next cycle: new ε and new weights after the updates


def test_target_every_sets_the_target_cadence():
    """polyak 0 makes the target a copy of the online nets at each target update. With 3 updates per cycle and
    a target update after every 2nd, the target must be the online nets after update 2: what a run of 2 updates
    per cycle holds at its end (same seed, so the same rollout and the same replay samples)."""
    base = dataclasses.replace(TINY, n_cycles=1, polyak=0.0)
    runs = {}
    for name, n_batches, every in (("every2", 3, 2), ("two", 2, 0), ("every1", 3, 1)):
        trainer = make_train(PointReach(), dataclasses.replace(base, n_batches=n_batches, target_every=every))
        runs[name], _ = trainer.epoch(trainer.init(jax.random.PRNGKey(4)))
    leaves = lambda ts, field: jax.tree.leaves(getattr(ts, field))
    for field in ("actor_params", "critic_params"):
        for a, b in zip(leaves(runs["every2"], "target_" + field), leaves(runs["two"], field)):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
        for a, b in zip(leaves(runs["every1"], "target_" + field), leaves(runs["every1"], field)):
            np.testing.assert_array_equal(a, b)                # updated after the last step too
    online, target = leaves(runs["every2"], "actor_params"), leaves(runs["every2"], "target_actor_params")
    assert not all(np.allclose(a, b) for a, b in zip(online, target))  # update 3 came after the last target update


def test_blowups_stay_out_of_buffer_and_normaliser():
    env = PointReach(blowup_every=3)
    cfg = dataclasses.replace(TINY, n_cycles=3, n_batches=2, buffer_size=2400)
    trainer = make_train(env, cfg)
    ts, metrics = trainer.epoch(trainer.init(jax.random.PRNGKey(2)))
    stored = cfg.n_cycles * cfg.num_envs
    valid = np.asarray(ts.replay.valid)
    assert not valid[stored:].any()                           # never-written slots are not valid
    valid = valid[:stored]
    assert 0 < valid.sum() < len(valid)                       # some episodes blew up, some did not
    np.testing.assert_allclose(metrics["train/blowup_rate"], 1 - valid.mean(), atol=1e-6)
    for leaf in jax.tree.leaves(ts.replay.episodes):
        assert np.all(np.isfinite(np.asarray(leaf, np.float64)))
    obs = np.asarray(ts.replay.episodes.obs)[:stored]
    assert np.any(obs[~valid] == 0)                           # the NaN steps were stored as zeros
    assert float(ts.obs_norm.count) == valid.sum() * env.episode_length
    assert float(ts.goal_norm.count) == valid.sum() * env.episode_length
    for leaf in jax.tree.leaves((ts.obs_norm, ts.goal_norm, ts.actor_params, ts.critic_params)):
        assert np.all(np.isfinite(leaf))
    assert np.isfinite(metrics["critic_loss"]) and np.isfinite(metrics["train/return"])


def test_demo_envs_play_the_demonstration_inside_the_epoch():
    """--demo-envs: the first k envs of every training rollout take the demo policy's actions (here the straight
    line to the goal), are stored flagged 1, and are left out of the train/ stats, which stay the learner's."""
    env = PointReach()
    to_goal = lambda states, key: jnp.pad(jnp.clip(states.obs["observation"][:, 2:] / 0.3, -1, 1), ((0, 0), (0, 2)))
    cfg = dataclasses.replace(TINY, n_cycles=2, n_batches=2, demo_envs=3)
    with pytest.raises(ValueError, match="demo_policy"):
        make_train(env, cfg)
    trainer = make_train(env, cfg, demo_policy=to_goal)
    ts, metrics = trainer.epoch(trainer.init(jax.random.PRNGKey(4)))
    eps = jax.tree.map(np.asarray, ts.replay.episodes)
    demo = eps.info["demo"][:cfg.n_cycles * cfg.num_envs].reshape(cfg.n_cycles, cfg.num_envs, -1)
    np.testing.assert_array_equal(demo[:, :3], 1.0)
    np.testing.assert_array_equal(demo[:, 3:], 0.0)
    u = eps.u[:cfg.n_cycles * cfg.num_envs].reshape(cfg.n_cycles, cfg.num_envs, env.episode_length, -1)
    want = np.pad(np.clip(eps.obs[:, :-1, 2:] / 0.3, -1, 1), ((0, 0), (0, 0), (0, 2)))
    want = cfg.max_u * want[:cfg.n_cycles * cfg.num_envs].reshape(u.shape)
    np.testing.assert_allclose(u[:, :3], want[:, :3], atol=1e-6)
    assert not np.allclose(u[:, 3:], want[:, 3:], atol=1e-2)
    # The straight line reaches the goal within 10 steps of 0.3; the untrained learner mostly does not.
    assert metrics["train/demo_return"] > metrics["train/return"] + 2.0
    assert "demo_return" not in metrics  # the test rollouts play no demos
    assert cfg.flags_demos and not dataclasses.replace(cfg, demo_envs=0).flags_demos


def test_dagger_labels_every_state_with_the_demonstration():
    """--dagger: every stored transition, the learner's own included, carries the demo policy's action at its
    state (the straight line to the goal, recomputed here from the stored observations); the demo envs' label is
    the action they took, and the learner's actions are not the labels."""
    env = PointReach()
    to_goal = lambda states, key: jnp.pad(jnp.clip(states.obs["observation"][:, 2:] / 0.3, -1, 1), ((0, 0), (0, 2)))
    with pytest.raises(ValueError, match="dagger labels are followed by the cloning term: it needs bc_weight > 0"):
        dataclasses.replace(TINY, dagger=True).validate()
    for demo_envs in (0, 2):
        cfg = dataclasses.replace(TINY, n_cycles=2, n_batches=2, demo_envs=demo_envs, dagger=True, bc_weight=1.0)
        with pytest.raises(ValueError, match="dagger needs a demonstration policy"):
            make_train(env, cfg) if not demo_envs else make_train(env, dataclasses.replace(cfg, demo_envs=0))
        trainer = make_train(env, cfg, demo_policy=to_goal)
        ts, metrics = trainer.epoch(trainer.init(jax.random.PRNGKey(5)))
        n = cfg.n_cycles * cfg.num_envs
        eps = jax.tree.map(lambda x: np.asarray(x)[:n], ts.replay.episodes)
        want = cfg.max_u * np.pad(np.clip(eps.obs[:, :-1, 2:] / 0.3, -1, 1), ((0, 0), (0, 0), (0, 2)))
        np.testing.assert_allclose(eps.info["label"], want, atol=1e-6)
        learner = eps.info["demo"][:, 0] == 0
        assert learner.sum() == n - cfg.n_cycles * demo_envs
        np.testing.assert_allclose(eps.u[~learner], eps.info["label"][~learner], atol=1e-6)
        assert not np.allclose(eps.u[learner], eps.info["label"][learner], atol=1e-2)
        assert np.isfinite(metrics["bc_loss"]) and float(metrics["bc_share"]) > 0


def test_config_validation():
    with pytest.raises(ValueError, match="num_envs"):
        TrainConfig(num_envs=0).validate()
    with pytest.raises(ValueError, match="polyak"):
        TrainConfig(polyak=1.0).validate()
    with pytest.raises(ValueError, match="target_every"):
        TrainConfig(target_every=-1).validate()
    with pytest.raises(ValueError, match="noisy_critic"):
        TrainConfig(noisy_critic=True).validate()
    assert ddpg_her.TrainConfig().validate().gamma is None


def test_bc_loss_clones_only_the_demo_actions_the_critic_prefers():
    """A hand-worked Q-filter (Nair et al. 2018): pi(s) = a for every state, Q(s, u) = -(u - c)^2 with c in og[1].

    Row 0 is a demo whose action hits c (Q 0 > Q(pi) -1): cloned. Row 1 is a demo rated equal to pi (-0.25 both):
    not cloned. Row 2 is the learner's own transition: never cloned. So bc = (1 - 2)^2 over one row."""
    pi = lambda params, noise, og: params["a"] * og[..., :1]
    q = lambda params, noise, og, u: -jnp.sum((u - og[..., 1:2]) ** 2, axis=-1)
    batch = {"og": jnp.array([[1.0, 2.0], [1.0, 0.5], [1.0, 3.0]]), "u": jnp.array([[2.0], [0.0], [1.5]]),
             "w": jnp.ones(3), "demo": jnp.array([1.0, 1.0, 0.0])}
    noise = {"actor": None, "critic": None}
    params = {"a": jnp.array(1.0)}
    _, plain = make_losses(pi, q, 0.9, (-10.0, 0.0), action_l2=0.0, max_u=1.0)
    _, cloned = make_losses(pi, q, 0.9, (-10.0, 0.0), action_l2=0.0, max_u=1.0, bc_weight=2.0)
    loss0, aux0 = plain(params, None, batch, noise)
    assert float(loss0) == pytest.approx(1.75) and aux0 == {}  # -mean(-1, -0.25, -4)
    (loss, aux), grad = jax.value_and_grad(cloned, has_aux=True)(params, None, batch, noise)
    assert float(loss) == pytest.approx(1.75 + 2.0 * 1.0)
    assert float(aux["bc_loss"]) == pytest.approx(1.0) and float(aux["bc_share"]) == pytest.approx(0.5)
    # d/da: the DDPG term mean(2(a - c)) = -5/3, the cloning term 2 x 2(a - 2) = -4; the filter has no gradient
    assert float(grad["a"]) == pytest.approx(-5.0 / 3.0 - 4.0)
    # Without the filter both demo rows are cloned: bc = ((1 - 2)^2 + (1 - 0)^2) / 2 = 1, and its gradient,
    # 2 x mean(2(a - 2), 2(a - 0)) at a = 1, is 0: the two demos pull a both ways
    _, unfiltered = make_losses(pi, q, 0.9, (-10.0, 0.0), action_l2=0.0, max_u=1.0, bc_weight=2.0, bc_q_filter=False)
    (loss, aux), grad = jax.value_and_grad(unfiltered, has_aux=True)(params, None, batch, noise)
    assert float(aux["bc_share"]) == pytest.approx(1.0) and float(aux["bc_loss"]) == pytest.approx(1.0)
    assert float(grad["a"]) == pytest.approx(-5.0 / 3.0)
    # DAgger labels: every row is cloned toward its label, the learner's row 2 too (label 3 = c: Q 0 > Q(pi) -4),
    # still Q-filtered (row 1's label 0 is rated equal to pi: not cloned). bc = ((1 - 2)^2 + (1 - 3)^2) / 2 = 2.5,
    # and its gradient 2 x mean(2(a - 2), 2(a - 3)) = -6
    labelled = {**batch, "label": jnp.array([[2.0], [0.0], [3.0]])}
    _, dagger = make_losses(pi, q, 0.9, (-10.0, 0.0), action_l2=0.0, max_u=1.0, bc_weight=2.0, dagger=True)
    (loss, aux), grad = jax.value_and_grad(dagger, has_aux=True)(params, None, labelled, noise)
    assert float(aux["bc_loss"]) == pytest.approx(2.5) and float(aux["bc_share"]) == pytest.approx(2.0 / 3.0)
    assert float(loss) == pytest.approx(1.75 + 2.0 * 2.5)
    assert float(grad["a"]) == pytest.approx(-5.0 / 3.0 - 6.0)


def test_make_train_refuses_an_env_built_for_another_batch():
    """The env owns its batch size (Warp sizes its buffers by it): a learner of another --num-envs is refused in one
    line, before anything is traced; an env of the same batch, or one that does not say, is taken."""
    class Built(PointReach):
        num_envs = 3

    with pytest.raises(ValueError, match=r"^the env was built for num_envs 3 but the learner steps --num-envs 8: "
                                         r"build it with make_env\(cfg, num_envs=8\)$"):
        make_train(Built(), TINY)
    Built.num_envs = TINY.num_envs
    assert make_train(Built(), TINY).capacity > 0


# ------------------------------------------------------------------ many runs in one program
def test_run_i_of_a_many_run_program_equals_a_one_run_program():
    """Three learners vmapped in one program (seeds 5, 6, 7): run 2 equals a one-run learner of seed 7 after two
    epochs, on every metric and parameter; the runs differ from each other (their keys do)."""
    cfg = dataclasses.replace(TINY, n_cycles=4)
    many = make_train(PointReach(), cfg, runs=3)
    one = make_train(PointReach(), cfg)
    ts_k, ts_1 = many.init(ddpg_her.init_keys(5, 3)), one.init(ddpg_her.init_keys(7))
    for _ in range(2):
        ts_k, m_k = many.epoch(ts_k)
        ts_1, m_1 = one.epoch(ts_1)
    m_k, m_1 = jax.device_get((m_k, m_1))
    assert set(m_k) == set(m_1) and all(np.shape(v) == (3,) for v in m_k.values())
    for k in m_1:
        np.testing.assert_allclose(m_k[k][2], m_1[k], rtol=1e-5, atol=1e-5, err_msg=k)
    run2 = ddpg_her.run_state(ts_k, 2)
    for a, b in zip(jax.tree.leaves((run2.actor_params, run2.critic_params, run2.obs_norm)),
                    jax.tree.leaves((ts_1.actor_params, ts_1.critic_params, ts_1.obs_norm))):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(run2.replay.valid, ts_1.replay.valid)
    assert int(run2.env_steps) == int(ts_1.env_steps) and int(run2.epoch) == 2
    assert not np.allclose(m_k["critic_loss"][0], m_k["critic_loss"][1])  # independent runs, not copies
    # chunks of the epoch over the run axis give the epoch too
    back = ddpg_her.stack_runs([ddpg_her.run_state(ts_k, i) for i in range(3)])
    outs = []
    for start in range(0, many.cycles, 1):
        back, out = many.chunk(back, start, 1)
        outs.append(out)
    _, m_c = many.finish(back, outs)
    ts_1, m_1 = one.epoch(ts_1)
    np.testing.assert_allclose(jax.device_get(m_c["success_rate"])[2], m_1["success_rate"], atol=1e-5)
    np.testing.assert_allclose(jax.device_get(m_c["critic_loss"])[2], m_1["critic_loss"], rtol=1e-4)


def test_runs_must_be_a_positive_int():
    with pytest.raises(ValueError, match="runs must be an int >= 1, got 0"):
        make_train(PointReach(), TINY, runs=0)
