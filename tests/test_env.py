"""Every preset and task under jit: reset and step shapes, 200 random steps without NaN, AutoReset,
known-answer task semantics, registered objects, scene randomisation, collision filtering and config errors.

The `single` preset's jit/NaN checks live in test_physics.py, which compiles that scene anyway. Each case
here compiles one function: AutoReset reset + lax.scan of 200 AutoReset steps, batched with lax.map.
"""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco.mjx._src import collision_driver

from mjx_declutter import config, scene
from mjx_declutter.env import AutoReset, DeclutterEnv, make_env

B, T = 2, 200
CASES = ("multi", "dense", "reach", "push")


def _rollout(env):
    # lax.map over the batch (what the env itself does under vmap on a CPU: env._sequential_under_vmap).
    # test_physics.py checks that vmap and lax.map agree.
    def run(keys, actions):
        s0 = jax.lax.map(env.reset, keys)

        def body(s, a):
            s = jax.lax.map(lambda sa: env.step(*sa), (s, a))
            out = {"obs": s.obs, "final_obs": s.info["final_obs"], "reward": s.reward, "done": s.done,
                   "t": s.info["t"], "blowup": s.info["blowup"], "finite": jnp.isfinite(s.data.qpos).all(-1),
                   "metrics": s.metrics}
            return s, out
        sT, traj = jax.lax.scan(body, s0, jnp.swapaxes(actions, 0, 1))
        return s0, sT, traj
    return jax.jit(run)


@pytest.fixture(scope="module", params=CASES)
def case(request):
    env = AutoReset(make_env(config.preset(request.param), num_envs=B))
    keys = jax.random.split(jax.random.PRNGKey(7), B)
    actions = jax.random.uniform(jax.random.PRNGKey(8), (B, T, 4), minval=-1, maxval=1)
    s0, sT, traj = _rollout(env)(keys, actions)
    return request.param, env, s0, sT, jax.tree_util.tree_map(np.asarray, traj)


def test_shapes_and_no_nan(case):
    name, env, s0, sT, traj = case
    assert s0.obs["observation"].shape == (B, env.obs_size)
    assert s0.obs["achieved_goal"].shape == (B, env.goal_size)
    assert s0.obs["desired_goal"].shape == (B, env.goal_size)
    assert traj["obs"]["observation"].shape == (T, B, env.obs_size)
    assert traj["reward"].shape == (T, B) and traj["done"].shape == (T, B)
    assert traj["finite"].all(), f"{name}: non-finite qpos"
    for k, v in traj["obs"].items():
        assert np.isfinite(v).all(), f"{name}: non-finite {k}"
    assert np.isfinite(traj["reward"]).all()
    expected = {"reach": (10, 3), "push": (25, 3)}.get(name, (10 + 6 * 3 + 1, 3 * 3 + 1))
    assert (env.obs_size, env.goal_size) == expected


def test_autoreset(case):
    name, env, s0, sT, traj = case
    done = traj["done"] > 0
    for b in range(B):
        ends = np.nonzero(done[:, b])[0]
        if not traj["blowup"][:, b].any():  # time limits only: every 50 steps
            np.testing.assert_array_equal(ends, np.arange(env.episode_length - 1, T, env.episode_length))
        assert (traj["t"][ends, b] == 0).all(), "the env after a done step is a fresh episode"
        grip0 = np.asarray(scene.GRIPPER_INIT[env.cfg.task])
        np.testing.assert_allclose(traj["obs"]["observation"][ends, b, :3], np.tile(grip0, (len(ends), 1)),
                                   atol=1e-4)
        # final_obs is the pre-reset observation at done steps, and the observation itself otherwise.
        live = ~done[:, b]
        np.testing.assert_array_equal(traj["final_obs"]["observation"][live, b], traj["obs"]["observation"][live, b])
        assert not np.allclose(traj["final_obs"]["observation"][ends, b], traj["obs"]["observation"][ends, b])


def test_known_answer_tasks(case):
    name, env, s0, sT, traj = case
    if name not in ("reach", "push"):
        pytest.skip("reach/push only")
    cfg = env.cfg
    grip0 = np.asarray(scene.GRIPPER_INIT[cfg.task])
    dg = np.asarray(s0.obs["desired_goal"])
    assert (np.abs(dg[:, :2] - grip0[:2]) <= cfg.target_range + 1e-6).all()
    if name == "reach":
        assert (np.abs(dg - grip0) <= cfg.target_range + 1e-6).all()
    else:
        obj = np.asarray(s0.obs["achieved_goal"])
        d = np.linalg.norm(obj[:, :2] - grip0[:2], axis=-1)
        assert (d >= cfg.min_obj_gripper_dist).all() and (np.abs(obj[:, :2] - grip0[:2]) <= cfg.obj_range).all()
        np.testing.assert_allclose(dg[:, 2], obj[:, 2], atol=1e-6)  # goal on the table, as FetchPush
    # Rewards are -(d > 0.05) and agree with compute_reward on the logged goals.
    ag, g = traj["obs"]["achieved_goal"], traj["obs"]["desired_goal"]
    live = traj["done"] == 0
    d = np.linalg.norm(ag - g, axis=-1)
    np.testing.assert_array_equal(traj["reward"][live], -(d[live] > 0.05).astype(np.float32))
    np.testing.assert_array_equal(np.asarray(env.compute_reward(ag, g, {}))[live], traj["reward"][live])


def test_registered_objects(case):
    name, env, s0, sT, traj = case
    if env.cfg.task != "declutter":
        pytest.skip("declutter only")
    cfg, r = env.cfg, env.n_registered
    pos = np.asarray(s0.data.xpos[:, env.ids.obj_body])
    for b in range(B):
        for i, slot in enumerate(env.slots[:cfg.n_registered_occluded]):
            assert slot.role == "lower"
            above = [j for j, s in enumerate(env.slots) if s.stack == slot.stack and s.level > slot.level]
            assert above and all(np.linalg.norm(pos[b, j, :2] - pos[b, i, :2]) < 0.01 for j in above)
            assert all(pos[b, j, 2] > pos[b, i, 2] for j in above)
        assert all(s.role != "lower" for s in env.slots[cfg.n_registered_occluded:r])
    assert cfg.goal_side == "gripper"  # the default: achieved = gripper repeated, desired = registered objects
    obs0 = np.asarray(s0.obs["observation"])
    reg = obs0[:, 10:10 + 3 * r]  # observation: grip 3, fingers 2, grip velp 3, finger vel 2, registered 3R, ...
    np.testing.assert_allclose(reg, pos[:, :r].reshape(B, -1), atol=1e-6)
    np.testing.assert_allclose(np.asarray(s0.obs["desired_goal"])[:, :3 * r], reg, atol=1e-6)
    np.testing.assert_allclose(np.asarray(s0.obs["achieved_goal"])[:, :3 * r], np.tile(obs0[:, :3], r), atol=1e-6)
    # Objects do not start interpenetrating: stacks and cells are laid out by height and footprint.
    assert np.abs(traj["obs"]["observation"][0][:, 10:10 + 3 * r] - reg).max() < 0.05


def test_scene_randomisation(case):
    name, env, s0, sT, traj = case
    if name != "multi":
        pytest.skip("multi only")
    sc = jax.tree_util.tree_map(np.asarray, s0.info["scene"])
    cfg = env.cfg
    boxes = np.array([s.shape == "box" for s in env.slots])
    size = sc["size"][:, boxes]
    assert ((size >= cfg.size_min - 1e-7) & (size <= cfg.size_max + 1e-7)).all()
    assert not np.allclose(sc["size"][0], sc["size"][1]) and not np.allclose(sc["rgba"][0], sc["rgba"][1])
    np.testing.assert_allclose(sc["mass"][:, boxes], cfg.density * 8 * size.prod(-1), rtol=1e-5)
    assert len({s.shape for s in env.slots}) > 1


def test_presets_meet_the_issue():
    multi, dense = config.preset("multi"), config.preset("dense")
    assert multi.n_objects >= 12 and multi.n_stacks >= 2
    assert dense.n_objects >= 30
    single = config.preset("single")
    assert (single.n_objects, single.n_stacks, single.stack_height) == (3, 1, 2)
    assert config.EnvConfig().reward == "exp6" and config.EnvConfig().obs_goal == 3
    assert config.EnvConfig().n_registered == 3


def test_collision_filtering():
    env = DeclutterEnv(config.preset("single"))
    m = env.mj_model
    name = lambda g: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom{g}"
    robot = {g for g in range(m.ngeom) if m.geom_group[g] == 1}
    objects = set(env.ids.obj_geom.tolist())
    table = {m.geom("table_top").id}
    pairs = {tuple(sorted((g1, g2))) for g1, g2, _ in collision_driver.geom_pairs(m)}
    for g1, g2 in pairs:
        assert not (g1 in robot and g2 in robot), (name(g1), name(g2))
        assert not ({g1, g2} & robot and {g1, g2} & table), (name(g1), name(g2))
        assert {g1, g2} & objects, (name(g1), name(g2))
    colliders = {m.geom(n).id for n in ("forearm", "palm", "left_finger_geom", "right_finger_geom")}
    for o in objects:
        assert all(tuple(sorted((c, o))) in pairs for c in colliders | table)
    assert all(m.geom_group[g] == 0 for g in objects | table)


@pytest.mark.parametrize("overrides, message", [
    (dict(task="grasp"), "task must be one of"),
    (dict(reward="exp7"), "reward must be one of"),
    (dict(obs_goal=4), "obs_goal must be 1, 2 or 3"),
    (dict(n_registered=5), "n_registered must be in [1, n_objects=3]"),
    (dict(n_registered_occluded=2), "exceeds the stacked lower objects (1)"),
    (dict(n_stacks=2), "n_stacks * stack_height (4) exceeds n_objects (3)"),
    (dict(size_min=0.05, size_max=0.03), "need 0 < size_min <= size_max"),
    (dict(shapes=("cylinder",)), "shapes must be a non-empty subset"),
    (dict(impl="cuda"), "impl must be one of"),
    (dict(off_table_penalty=-1.0), "off_table_penalty must be >= 0"),
    (dict(substeps=0), "need timestep > 0 and substeps >= 1"),
])
def test_config_validation(overrides, message):
    with pytest.raises(ValueError) as err:
        config.preset("single", **overrides)
    assert message in str(err.value) and "\n" not in str(err.value)


def test_config_unknown_preset_and_field():
    with pytest.raises(ValueError, match="preset must be one of"):
        config.preset("huge")
    with pytest.raises(ValueError, match="unknown EnvConfig field"):
        config.preset("single", n_objcts=4)
    with pytest.raises(ValueError, match="task 'push' needs n_objects == 1"):
        config.preset("push", n_objects=2)


def test_sequential_under_vmap_closes_over_unbatched_args():
    """The CPU batching rule of the physics (env._sequential_under_vmap): a lax.map over the batched leaves only,
    with the unbatched ones (a shared model) closed over, and the same values as the plain function per env."""
    from mjx_declutter import env as env_lib
    fn = lambda m, d: {"y": m["a"] * d + m["b"], "z": d.sum()}
    f = env_lib._sequential_under_vmap(fn)
    m, d = {"a": jnp.arange(3.0), "b": jnp.float32(2.0)}, jnp.arange(6.0).reshape(3, 2)
    axes = ({"a": 0, "b": None}, 0)
    out = jax.vmap(f, in_axes=axes)(m, d)
    ref = jax.vmap(fn, in_axes=axes)(m, d)
    for k in ("y", "z"):
        np.testing.assert_array_equal(out[k], ref[k])
    assert "scan" in str(jax.make_jaxpr(jax.vmap(f, in_axes=axes))(m, d))  # mapped, not vectorised
    m0 = {"a": m["a"][1], "b": m["b"]}
    np.testing.assert_array_equal(f(m0, d[1])["y"], ref["y"][1])  # unbatched: the function itself


@pytest.fixture(scope="module")
def single():
    """The `single` scene: a reset and its compiled unbatched step, shared by the off-table tests."""
    env = DeclutterEnv(config.preset("single"))
    return env, jax.jit(env.reset)(jax.random.PRNGKey(5)), jax.jit(env.step)


def _moved(env, state, i, x=None, vx=None):
    """The state with object i's centre at x (m) and its linear velocity along x at vx (m/s)."""
    q, v = int(env.ids.obj_qpos[i]), int(env.ids.obj_qvel[i])
    d = state.data
    qpos = d.qpos if x is None else d.qpos.at[q].set(x)
    qvel = d.qvel if vx is None else d.qvel.at[v].set(vx)
    return state.replace(data=d.replace(qpos=qpos, qvel=qvel))


def _park_pose(env, state, i):
    xy = scene.park_xy(env.n_objects)[i]
    return np.r_[xy, scene.TABLE_TOP + float(env.half_height(state.info["scene"]["size"])[i])]


def test_an_object_off_the_table_is_parked_counted_and_penalised(single):
    """declutter: an object past the table's edge is parked at rest at its place, out of the camera's view, in
    that step; the step is no blowup, counts it once in off_table and pays -off_table_penalty, which
    compute_reward on the stored info gives too, for relabelled goals as well; the state stays finite after."""
    from mjx_declutter.render import BatchRenderer, RenderConfig
    env, s0, step = single
    i = next(k for k, s in enumerate(env.slots) if s.role == "free")  # registered: the observation holds it
    off = _moved(env, s0, i, x=scene.TABLE_POS[0] + scene.TABLE_HALF[0] + 0.1)  # 10 cm past the edge
    s1 = step(off, jnp.zeros(4))
    assert float(s1.metrics["off_table"]) == float(s1.info["off_table"]) == 1.0
    assert not bool(s1.info["blowup"]) and float(s1.done) == 0.0 and float(s1.metrics["blowup"]) == 0.0
    np.testing.assert_array_equal(s1.info["parked"], np.arange(env.n_objects) == i)
    q, v, park = int(env.ids.obj_qpos[i]), int(env.ids.obj_qvel[i]), _park_pose(env, s0, i)
    np.testing.assert_allclose(s1.data.qpos[q:q + 3], park, atol=1e-6)
    np.testing.assert_array_equal(s1.data.qvel[v:v + 6], np.zeros(6))
    np.testing.assert_allclose(s1.obs["observation"][10 + 3 * i:13 + 3 * i], park, atol=1e-6)  # kinematics refreshed
    # The penalty: in the reward, its raw term, and compute_reward on the stored info (HER relabels with it).
    assert "off_table" in env.reward_info_keys and env.cfg.off_table_penalty == 5.0
    info = {k: s1.info[k] for k in env.reward_info_keys}
    none_off = {**info, "off_table": jnp.zeros(())}
    ag, dg = s1.obs["achieved_goal"], s1.obs["desired_goal"]
    assert float(env.compute_reward(ag, dg, info)) == float(s1.reward)
    assert float(env.compute_reward(ag, dg, none_off)) - float(s1.reward) == 5.0
    assert float(env.compute_reward(ag, ag, none_off)) - float(env.compute_reward(ag, ag, info)) == 5.0
    assert float(s1.metrics["reward/off_table"]) == 1.0
    # Out of the camera's view: the render loses the object.
    with BatchRenderer(env, RenderConfig(height=60, width=80)) as r:
        pix = r.visible_pixels(r.render(jax.tree.map(lambda a, b: jnp.stack([a, b]), off, s1))[1])
    assert pix[0, i] > 0 and pix[1, i] == 0
    # Many steps of an arm moving about: finite, no blowup, the parked object stays put and is counted once.
    s, counted = s1, 1.0
    for k in range(60):
        s = step(s, jnp.array([np.sin(0.3 * k), np.cos(0.2 * k), -0.5 * np.sin(0.1 * k), 0.0]))
        assert np.isfinite(s.data.qpos).all() and np.isfinite(s.data.qvel).all() and not bool(s.info["blowup"])
        counted += float(s.metrics["off_table"])
    np.testing.assert_allclose(s.data.qpos[q:q + 3], park, atol=1e-6)
    assert bool(s.info["parked"][i]) and counted == float(s.info["parked"].sum())


def test_an_object_pushed_off_is_parked_once(single):
    """Sliding over the edge, not placed past it: the step it crosses counts it, later steps do not."""
    env, s0, step = single
    i = next(k for k, s in enumerate(env.slots) if s.role == "free")
    s = _moved(env, s0, i, x=scene.TABLE_POS[0] + scene.TABLE_HALF[0] - 0.03, vx=1.5)  # 3 cm inside, 1.5 m/s out
    counts = []
    for _ in range(6):
        s = step(s, jnp.zeros(4))
        counts.append(float(s.metrics["off_table"]))
        assert not bool(s.info["blowup"])
    assert sum(counts) == 1.0 and counts[0] == 0.0  # one control step still on the table, then over the edge
    q = int(env.ids.obj_qpos[i])
    np.testing.assert_allclose(s.data.qpos[q:q + 3], _park_pose(env, s0, i), atol=1e-6)


def test_a_non_finite_state_is_a_blowup_and_not_off_table(single):
    """Non-finite qpos/qvel ends the episode as a blowup (reward 0), also with an object past the edge, which
    is then not counted as off the table."""
    env, s0, step = single
    nan = s0.replace(data=s0.data.replace(qvel=s0.data.qvel.at[0].set(jnp.nan)))
    both = _moved(env, nan, 1, x=scene.TABLE_POS[0] + scene.TABLE_HALF[0] + 0.1)
    for state in (nan, both):
        s1 = step(state, jnp.zeros(4))
        assert bool(s1.info["blowup"]) and float(s1.done) == 1.0 and float(s1.metrics["blowup"]) == 1.0
        assert float(s1.metrics["off_table"]) == float(s1.info["off_table"]) == 0.0 and float(s1.reward) == 0.0


def test_push_object_off_the_table_stays_a_blowup():
    """push keeps its old semantics: the object past the edge ends the episode as a blowup, counted as off_table
    (a parked box's position would become HER goals that no push reaches)."""
    env = make_env(config.preset("push"))
    s0 = jax.jit(env.reset)(jax.random.PRNGKey(5))
    s1 = jax.jit(env.step)(_moved(env, s0, 0, x=scene.TABLE_POS[0] + scene.TABLE_HALF[0] + 0.1), jnp.zeros(4))
    assert bool(s1.info["blowup"]) and float(s1.done) == 1.0 and float(s1.metrics["blowup"]) == 1.0
    assert float(s1.metrics["off_table"]) == 1.0 and not bool(s1.info["parked"].any())
    assert float(s1.data.qpos[int(env.ids.obj_qpos[0])]) > scene.TABLE_POS[0] + scene.TABLE_HALF[0]  # not moved
    assert env.reward_info_keys == ()


def test_obs_time_appends_the_elapsed_fraction():
    # The same reach episode with and without obs_time: one extra last entry, t / episode_length, and the rest equal.
    envs = [make_env(config.preset("reach", obs_time=on, episode_length=4)) for on in (False, True)]
    assert envs[1].obs_size == envs[0].obs_size + 1
    actions = jax.random.uniform(jax.random.PRNGKey(3), (3, 4), minval=-1, maxval=1)
    obs = []
    for env in envs:
        s = jax.jit(env.reset)(jax.random.PRNGKey(2))
        step, seen = jax.jit(env.step), [s.obs["observation"]]
        for a in actions:
            s = step(s, a)
            seen.append(s.obs["observation"])
        obs.append(np.asarray(seen))
    np.testing.assert_array_equal(obs[1][:, -1], np.arange(4) / 4)
    np.testing.assert_allclose(obs[1][:, :-1], obs[0], atol=1e-6)
