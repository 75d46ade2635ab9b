"""The env contract in code (env.py): make_env picks the task class, every class is a GoalEnv, the public ids
name the right MuJoCo objects, reward_range keeps the critic's target clip as it was, and MuJoCo Warp's
iteration-limit bits become step metrics (fake bitfields here; tests/test_warp.py has the real model).

Building an env costs a second of MuJoCo C settling; only the last test compiles an MJX step (reach).
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_declutter import config, ddpg_her
from mjx_declutter import env as env_lib
from mjx_declutter.env import AutoReset, DeclutterEnv, FetchEnv, GoalEnv, PushEnv, ReachEnv, make_env

TASKS = {"reach": ReachEnv, "push": PushEnv, "single": DeclutterEnv}


@pytest.fixture(scope="module")
def envs():
    return {name: make_env(config.preset(name), num_envs=3) for name in TASKS}


def test_make_env_returns_the_task_class(envs):
    for name, cls in TASKS.items():
        env = envs[name]
        assert type(env) is cls and env.task == env.cfg.task
        assert isinstance(env, GoalEnv) and isinstance(env, FetchEnv) and isinstance(AutoReset(env).env, GoalEnv)
        assert env.num_envs == 3 and env.action_size == 4 and env.episode_length == env.cfg.episode_length
    assert make_env(config.preset("reach")).num_envs == 1
    with pytest.raises(ValueError, match="num_envs must be >= 1, got 0"):
        make_env(config.preset("reach"), num_envs=0)


@pytest.mark.parametrize("cls, name", [(DeclutterEnv, "push"), (DeclutterEnv, "reach"), (PushEnv, "single"),
                                       (ReachEnv, "push")])
def test_a_task_class_refuses_another_task(cls, name):
    with pytest.raises(ValueError, match=r"serves task .*: build the env with make_env\(cfg\)") as e:
        cls(config.preset(name))
    assert "\n" not in str(e.value) and cls.__name__ in str(e.value)


def test_goal_env_is_abstract():
    with pytest.raises(TypeError):
        GoalEnv()  # pylint: disable=abstract-class-instantiated

    class NoStep(GoalEnv):
        def reset(self, key):
            return None

    with pytest.raises(TypeError, match="step"):
        NoStep()  # pylint: disable=abstract-class-instantiated


def test_ids_name_the_scene_objects(envs):
    for name in ("push", "single"):
        env = envs[name]
        m, ids = env.mj_model, env.ids
        assert ids.gripper == m.body("gripper").id
        for i in range(env.n_objects):
            body = m.body(f"obj{i}")
            assert ids.obj_body[i] == body.id and ids.obj_geom[i] == m.geom(f"obj{i}_geom").id
            assert m.geom_bodyid[ids.obj_geom[i]] == body.id
            joint = m.body_jntadr[body.id]
            assert m.jnt_type[joint] == 0  # mjJNT_FREE
            assert ids.obj_qpos[i] == m.jnt_qposadr[joint] and ids.obj_qvel[i] == m.jnt_dofadr[joint]
            np.testing.assert_array_equal(ids.obj_dofs[i], m.jnt_dofadr[joint] + np.arange(6))
        for k, j in enumerate(("left_finger", "right_finger")):
            assert ids.finger_qpos[k] == m.jnt_qposadr[m.joint(j).id]
            assert ids.finger_qvel[k] == m.jnt_dofadr[m.joint(j).id]
        assert len(ids.arm_qpos) == 7 and len(set(ids.arm_qpos.tolist()) & set(ids.obj_qpos.tolist())) == 0
    assert envs["reach"].ids.obj_body.shape == (0,)


def test_episode_model_carries_the_scene(envs):
    env = envs["single"]
    n = env.n_objects
    sp = {"size": jnp.full((n, 3), 0.02) + 0.001 * jnp.arange(n)[:, None], "rgba": jnp.ones((n, 4)),
          "mass": 0.1 + 0.01 * jnp.arange(n), "inertia": jnp.full((n, 3), 1e-4)}
    model = env.episode_model(sp)
    np.testing.assert_array_equal(np.asarray(model.geom_size)[env.ids.obj_geom], np.asarray(sp["size"]))
    np.testing.assert_array_equal(np.asarray(model.body_mass)[env.ids.obj_body], np.asarray(sp["mass"]))
    assert (env.grip_lo < env.grip_hi).all() and env.grip_lo.shape == (3,)
    assert env.ray_counter is None and make_env(config.preset("single", ray_count=4)).ray_counter is not None


def test_reward_range_keeps_the_target_clip(envs):
    gamma = 0.98
    for name, want in (("reach", (-1.0 / (1.0 - gamma), 0.0)), ("push", (-1.0 / (1.0 - gamma), 0.0)),
                       ("single", (-jnp.inf, jnp.inf))):
        env = envs[name]
        assert env.reward_range == ((-1.0, 0.0) if name != "single" else None)
        for e in (env, AutoReset(env)):
            assert ddpg_her.target_clip_range(ddpg_her.TrainConfig(), e, gamma) == want
    single = envs["single"]
    assert single.reward_terms[:4] == env_lib.REWARD_TERMS and "contours" in single.reward_info_keys
    assert envs["push"].reward_terms == () and envs["push"].reward_info_keys == ()
    ag = jnp.zeros((2, single.goal_size))
    info = {k: jnp.zeros(2) for k in single.reward_info_keys}
    assert set(single.compute_terms(ag, ag, info)) == set(single.reward_terms)
    assert envs["push"].compute_terms(ag[:, :3], ag[:, :3], {}) == {}


def test_overflow_flags_read_the_warp_bits():
    read = lambda bits: {k: bool(v) for k, v in env_lib.overflow_flags(jnp.asarray(bits, jnp.int32)).items()}
    assert read(0) == {"overflow": False, "solver_limit": False, "ls_limit": False}
    assert read(1 << 9) == {"overflow": False, "solver_limit": True, "ls_limit": False}
    assert read(1 << 10) == {"overflow": False, "solver_limit": False, "ls_limit": True}
    assert read((1 << 0) | (1 << 10)) == {"overflow": True, "solver_limit": False, "ls_limit": True}
    assert read(1 << 8) == read(0)  # EPA_HORIZON: neither a budget the env sizes nor an iteration limit
    for bit in (0, 1, 2, 3, 4, 7):
        assert read(1 << bit)["overflow"]
    all_bits = jnp.asarray((1 << 13) - 1, jnp.int32)
    cleared = int(env_lib.clear_limits(all_bits))
    assert cleared == int(all_bits) & ~((1 << 9) | (1 << 10)) and read(cleared)["overflow"]
    assert tuple(env_lib.overflow_flags(all_bits)) == env_lib.WARP_FLAGS


def test_iteration_limit_metrics_exist_and_are_zero_under_jax(envs):
    env = envs["reach"]
    assert env.impl == "jax"
    s0 = jax.jit(env.reset)(jax.random.PRNGKey(0))
    s1 = jax.jit(env.step)(s0, jnp.array([0.3, -0.2, 0.1, 0.0]))
    assert jax.tree_util.tree_structure(s0.metrics) == jax.tree_util.tree_structure(s1.metrics)
    for s in (s0, s1):
        for k in env_lib.WARP_FLAGS:
            assert s.metrics[k].dtype == jnp.float32 and float(s.metrics[k]) == 0.0, k
