"""compute_reward, each of exp1..exp6 (thesis Table 7.1), is_success and set_contours, against hand-computed
values. Only the contour test compiles MJX (a reset of `single`)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_declutter import config
from mjx_declutter.env import REWARD_SCALES, DeclutterEnv, make_env

GRIP = np.array([1.3, 0.75, 0.5])
# Three registered objects at 0.05 (near), 0.2 (far) and 0.099 (near) m from the gripper: 2 are near.
OBJS = GRIP + np.array([[0.05, 0.0, 0.0], [0.0, 0.2, 0.0], [0.0, 0.0, -0.099]])


def _goals(current, target):
    ag = np.r_[OBJS.ravel(), current].astype(np.float32)
    dg = np.r_[np.tile(GRIP, 3), target].astype(np.float32)
    return ag, dg


@pytest.fixture(scope="module")
def envs():
    return {(r, s): DeclutterEnv(config.preset("single", reward=r, obs_goal=s))
            for r in REWARD_SCALES for s in (1, 2, 3)}


# current 12, previous 10, starting 7: vs_prev 2, vs_start 5, increase +1, near 2.
# current 8, previous 10, starting 7: vs_prev -2, vs_start 1, increase -1, near 2.
HAND = {
    "exp1": (2.0, -2.0),
    "exp2": (2.0 + 2, -2.0 + 2),
    "exp3": (5.0 + 5 * 2, 1.0 + 5 * 2),
    "exp4": (2.0 + 10 * 2, -2.0 + 10 * 2),
    "exp5": (0.5 * 5 + 0.2 * 2 + 0.3 * 1, 0.5 * 1 + 0.2 * 2 - 0.3),
    "exp6": (5 * 5 + 10 * 2 + 15 * 1, 5 * 1 + 10 * 2 - 15),
}


@pytest.mark.parametrize("reward", sorted(HAND))
@pytest.mark.parametrize("structure", [1, 2, 3])
def test_reward_functions(envs, reward, structure):
    env = envs[(reward, structure)]
    currents = np.array([12.0, 8.0], np.float32)
    goals = [_goals(c, 99.0) for c in currents]
    ag = np.stack([g[0] for g in goals])
    dg = np.stack([g[1] for g in goals])
    if structure == 1:
        ag, dg = ag[:, :9], dg[:, :9]
    info = {"contours": jnp.asarray(currents), "contours_prev": jnp.full(2, 10.0),
            "contours_start": jnp.full(2, 7.0), "off_table": jnp.zeros(2)}
    r = np.asarray(jax.jit(env.compute_reward)(ag, dg, info))
    np.testing.assert_allclose(r, HAND[reward], rtol=1e-6)
    assert env.goal_size == ag.shape[-1]
    # Each object that left the table at the step costs off_table_penalty (default 5), whatever the goals.
    off = {**info, "off_table": jnp.array([1.0, 2.0])}
    np.testing.assert_allclose(env.compute_reward(ag, dg, off), np.asarray(HAND[reward]) - [5.0, 10.0], rtol=1e-6)
    np.testing.assert_allclose(env.compute_reward(ag, ag, info) - env.compute_reward(ag, ag, off), [5.0, 10.0])


def test_near_term_uses_the_goals_for_her(envs):
    """Relabelling the desired goal to the objects themselves makes every registered object 'near'."""
    env = envs[("exp6", 3)]
    ag, dg = _goals(10.0, 10.0)
    info = {"contours": 10.0, "contours_prev": 10.0, "contours_start": 10.0, "off_table": 0.0}
    assert float(env.compute_reward(ag, dg, info)) == 10 * 2
    assert float(env.compute_reward(ag, ag, info)) == 10 * 3


def test_reward_broadcasts_over_leading_axes(envs):
    env = envs[("exp6", 3)]
    ag, dg = _goals(12.0, 12.0)
    info = {"contours": jnp.full((4, 5), 12.0), "contours_prev": jnp.full((4, 5), 10.0),
            "contours_start": jnp.full((4, 5), 7.0), "off_table": jnp.zeros((4, 5))}
    r = env.compute_reward(np.broadcast_to(ag, (4, 5, 10)), np.broadcast_to(dg, (4, 5, 10)), info)
    assert r.shape == (4, 5)
    np.testing.assert_allclose(r, 60.0)


def test_is_success_declutter(envs):
    s3, s1 = envs[("exp6", 3)], envs[("exp6", 1)]
    ag, dg = _goals(12.0, 12.0)
    assert bool(s3.is_success(ag, dg))
    ag2, dg2 = _goals(11.0, 12.0)
    assert not bool(s3.is_success(ag2, dg2))
    assert not bool(s1.is_success(ag[:9], dg[:9]))  # one registered object is 0.2 m away
    assert bool(s1.is_success(ag[:9], ag[:9]))


def test_off_table_penalty_is_configurable_and_zero_stores_no_more_info():
    """The penalty scales with the field; at 0 the term, its info key and its metric are gone, so such runs (and
    runs from before the field, checkpoint.LEGACY_ENV_DEFAULTS) store the per-transition info they always did."""
    ag, dg = _goals(12.0, 12.0)
    info = {"contours": 12.0, "contours_prev": 10.0, "contours_start": 7.0}
    three = DeclutterEnv(config.preset("single", off_table_penalty=3.0))
    zero = DeclutterEnv(config.preset("single", off_table_penalty=0.0))
    assert three.reward_info_keys == ("contours", "contours_prev", "contours_start", "off_table")
    assert zero.reward_info_keys == ("contours", "contours_prev", "contours_start")
    assert "off_table" in three.reward_terms and "off_table" not in zero.reward_terms
    exp6 = 5 * 5 + 10 * 2 + 15 * 1
    assert float(three.compute_reward(ag, dg, {**info, "off_table": 2.0})) == pytest.approx(exp6 - 6.0)
    assert float(zero.compute_reward(ag, dg, info)) == pytest.approx(exp6)  # no off_table key needed
    assert "reward/off_table" not in jax.eval_shape(zero.reset, jax.random.PRNGKey(0)).metrics


@pytest.mark.parametrize("task", ["reach", "push"])
def test_fetch_reward_and_success(task):
    env = make_env(config.preset(task))
    goal = np.array([1.3, 0.75, 0.45], np.float32)
    ag = goal + np.array([[0.049, 0, 0], [0.051, 0, 0], [0.03, 0.03, 0.03], [0, 0, 0]], np.float32)
    dg = np.tile(goal, (4, 1))
    np.testing.assert_array_equal(env.compute_reward(ag, dg, {}), [0.0, -1.0, -1.0, 0.0])
    np.testing.assert_array_equal(env.is_success(ag, dg), [True, False, False, True])


def test_set_contours_semantics():
    env = DeclutterEnv(config.preset("single", obs_goal=3))
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    set_c = jax.jit(env.set_contours)
    keys = ("contours", "contours_prev", "contours_start", "contours_max")
    seen = []
    for c in (20.0, 25.0, 22.0):
        state = set_c(state, c)
        seen.append([float(state.info[k]) for k in keys])
    # first measurement sets all four; later ones shift current -> previous and raise max.
    assert seen == [[20, 20, 20, 20], [25, 20, 20, 25], [22, 25, 20, 25]]
    assert float(state.obs["achieved_goal"][-1]) == 22 and float(state.obs["desired_goal"][-1]) == 25
    assert float(state.obs["observation"][-1]) == 22
    env2 = DeclutterEnv(config.preset("single", obs_goal=2))
    assert env2.goal_size == env.goal_size
    # The step reward uses the injected counts: exp6 with current 22, previous 25, starting 20.
    info = state.info
    r = env.compute_reward(state.obs["achieved_goal"], state.obs["desired_goal"], info)
    near = float(np.sum(np.linalg.norm(np.asarray(state.obs["achieved_goal"][:9]).reshape(3, 3)
                                       - np.asarray(state.obs["desired_goal"][:9]).reshape(3, 3), axis=-1) < 0.1))
    assert float(r) == pytest.approx(5 * 2 + 10 * near - 15)
    # Structure 2's contour target is the previous count (22), structure 3's the episode's max (25).
    state2, set_c2 = jax.jit(env2.reset)(jax.random.PRNGKey(0)), jax.jit(env2.set_contours)
    for c in (20.0, 25.0, 22.0, 21.0):
        state2 = set_c2(state2, c)
    state = set_c(state, 21.0)
    assert float(state2.obs["desired_goal"][-1]) == 22 and float(state.obs["desired_goal"][-1]) == 25
    assert float(state2.obs["achieved_goal"][-1]) == float(state.obs["achieved_goal"][-1]) == 21


def test_goal_side_swaps_the_goals_not_the_rewards():
    """goal_side 'registered' is thesis Table 7.2 as written; 'gripper' (default) swaps the position parts. Real
    rewards and success are the same; under HER only the gripper side relabels with targets the arm can reach."""
    key = jax.random.PRNGKey(4)
    envs = {side: DeclutterEnv(config.preset("single", goal_side=side)) for side in config.GOAL_SIDES}
    st = {side: jax.jit(e.set_contours)(jax.jit(e.reset)(key), 21.0) for side, e in envs.items()}
    grip = np.asarray(st["gripper"].obs["observation"][:3])
    reg = np.asarray(st["gripper"].obs["observation"][10:19])
    np.testing.assert_allclose(st["gripper"].obs["achieved_goal"][:9], np.tile(grip, 3), atol=1e-6)
    np.testing.assert_allclose(st["gripper"].obs["desired_goal"][:9], reg, atol=1e-6)
    np.testing.assert_allclose(st["registered"].obs["achieved_goal"][:9], reg, atol=1e-6)
    np.testing.assert_allclose(st["registered"].obs["desired_goal"][:9], np.tile(grip, 3), atol=1e-6)
    for k in ("achieved_goal", "desired_goal"):  # the contour entries do not move
        assert float(st["gripper"].obs[k][-1]) == float(st["registered"].obs[k][-1]) == 21
    # Registered object 0 put 5 cm from the gripper, the others far: one is near either way.
    ag = st["gripper"].obs["achieved_goal"]
    g = jnp.concatenate([jnp.asarray(grip) + jnp.array([0.05, 0.0, 0.0]), jnp.asarray(grip) + 1.0,
                         jnp.asarray(grip) - 1.0, ag[-1:]])
    info = st["gripper"].info
    r = {side: float(e.compute_reward(ag, g, info)) for side, e in envs.items()}
    assert r["gripper"] == r["registered"] == pytest.approx(10.0)  # exp6: 10 x one near, no count change
    ok = {side: bool(e.is_success(ag, g)) for side, e in envs.items()}
    assert ok["gripper"] == ok["registered"]
    with pytest.raises(ValueError, match="goal_side must be one of"):
        config.preset("single", goal_side="objects").validate()


def test_the_runs_of_a_program_each_pay_their_own_reward_function(envs):
    """make_env's run_cfgs: under the program's run vmap, run i's compute_reward is the one-run env's of its
    config (the six Table 7.1 functions and two off-table penalties, on the hand example's goals)."""
    from mjx_declutter import variants
    cfgs = [config.preset("single", reward=r, off_table_penalty=p) for r in sorted(HAND) for p in (5.0, 2.0)]
    env = make_env(cfgs[0], run_cfgs=cfgs)
    ag, dg = (np.stack(x) for x in zip(*[_goals(c, 99.0) for c in (12.0, 8.0)]))
    info = {"contours": jnp.array([12.0, 8.0]), "contours_prev": jnp.full(2, 10.0),
            "contours_start": jnp.full(2, 7.0), "off_table": jnp.array([1.0, 0.0])}
    runs = jax.jit(variants.run_vmap(lambda _: env.compute_reward(ag, dg, info)))(jnp.arange(len(cfgs)))
    for cfg, r in zip(cfgs, np.asarray(runs)):
        np.testing.assert_allclose(r, np.asarray(HAND[cfg.reward]) - [cfg.off_table_penalty, 0.0], rtol=1e-6)
    with pytest.raises(ValueError, match="obs_goal changes the program's shapes"):
        make_env(cfgs[0], run_cfgs=[cfgs[0], config.preset("single", obs_goal=2)])
    with pytest.raises(ValueError, match="off_table_penalty 0 and > 0 store different transitions"):
        make_env(cfgs[0], run_cfgs=[cfgs[0], config.preset("single", off_table_penalty=0.0)])
