"""raycount.py against MuJoCo's own renderer: mjx.ray through each pixel centre must see what the OpenGL
segmentation render shows there, and the env's ray count (EnvConfig.ray_count) must be the count it rewards."""
import dataclasses

import jax
import numpy as np
import pytest

from mjx_declutter import config, raycount
from mjx_declutter.env import DeclutterEnv, make_env
from mjx_declutter.render import BatchRenderer, RenderConfig

ROWS = 60  # 60 x 80 rays
N = 8


@pytest.fixture(scope="module")
def env():
    return DeclutterEnv(config.preset("multi", ray_count=ROWS))


@pytest.fixture(scope="module")
def rollout(env):
    """States after reset and after 12 random steps (objects pushed about), and the step's previous counts."""
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(11), N))
    step = jax.jit(jax.vmap(env.step))
    first = states
    for t in range(12):
        prev = states.info["contours"]
        states = step(states, jax.random.uniform(jax.random.PRNGKey(100 + t), (N, 4), minval=-1, maxval=1))
    return first, states, prev


def _per_state(env, fn, states):
    return np.asarray(jax.jit(jax.vmap(lambda s: fn(env.episode_model(s.info["scene"]), s.data)))(states))


def test_rays_see_what_the_render_shows_pixel_by_pixel(env, rollout):
    _, states, _ = rollout
    counter = env.ray_counter
    with BatchRenderer(env, RenderConfig(height=counter.rows, width=counter.cols)) as r:
        _, seg = r.render(states)
    ids = _per_state(env, counter.hits, states).reshape(seg.shape)
    lookup = np.full(env.mj_model.ngeom + 1, -1)
    lookup[env.ids.obj_geom] = np.arange(env.n_objects)
    ray_seg = lookup[ids]  # object index per ray, -1 for table, floor and sky
    agree = (ray_seg == seg).mean()
    on_objects = (seg >= 0).mean()
    assert on_objects > 0.02  # objects cover part of the view, so agreement is not just the background
    assert agree > 0.99, f"rays and render agree on {agree:.4f} of pixels"
    # and the object pixels themselves, where a wrong pinhole or a flipped axis would show first
    obj = seg >= 0
    assert (ray_seg[obj] == seg[obj]).mean() > 0.95


def test_ray_count_matches_the_full_size_render(env, rollout):
    first, states, _ = rollout
    with BatchRenderer(env) as r:  # 240 x 320, the perception loop's reference
        vis = np.concatenate([r.visible_objects(r.render(s)[1]) for s in (first, states)])
    counts = np.concatenate([_per_state(env, env.ray_counter, s) for s in (first, states)])
    assert np.abs(counts - vis).max() <= 1
    assert np.abs(counts - vis).mean() <= 0.25, (counts, vis)
    assert vis.min() < env.n_objects  # stacks hide objects: a count of every object would pass otherwise


def test_env_writes_its_ray_count_every_step(env, rollout):
    first, states, prev = rollout
    np.testing.assert_array_equal(np.asarray(first.info["contours"]), _per_state(env, env.ray_counter, first))
    np.testing.assert_array_equal(np.asarray(first.info["contours_start"]), np.asarray(first.info["contours"]))
    assert np.asarray(states.info["contours_measured"]).all()
    np.testing.assert_array_equal(np.asarray(states.info["contours_prev"]), np.asarray(prev))
    np.testing.assert_array_equal(np.asarray(states.info["contours_start"]), np.asarray(first.info["contours"]))
    # exp6 rewards the count against the start, so the step's reward carries it without any perception loop
    terms = env.compute_terms(states.obs["achieved_goal"], states.obs["desired_goal"], states.info)
    np.testing.assert_allclose(np.asarray(terms["contours_vs_start"]),
                               np.asarray(states.info["contours"] - first.info["contours"]))


def test_lifting_a_stack_cover_reveals_the_object_under_it(env, rollout):
    from mujoco import mjx
    first, _, _ = rollout
    one = jax.tree.map(lambda x: x[0], first)  # a fresh scene: its stacks are intact
    model = env.episode_model(one.info["scene"])
    top = next(i for i, sl in enumerate(env.slots) if sl.role == "top")
    lower = next(i for i, sl in enumerate(env.slots) if sl.role == "lower" and sl.stack == env.slots[top].stack)
    away = lambda idx: mjx.kinematics(model, one.data.replace(
        qpos=one.data.qpos.at[env.ids.obj_qpos[np.array(idx)][:, None] + np.arange(3)].set(np.array([3.0, 0.0, 0.5]))))
    rays = np.asarray(env.ray_counter.rays_per_object(model, one.data))
    lifted = np.asarray(env.ray_counter.rays_per_object(model, away([top])))
    assert rays[lower] < env.ray_counter.min_rays <= lifted[lower]  # hidden under the cover, then seen
    assert lifted[top] == 0  # parked behind the camera
    assert float(env.ray_counter(model, away(range(env.n_objects)))) == 0


def test_bad_ray_count_is_one_line():
    with pytest.raises(ValueError, match="ray_count must be 0 or >= 3"):
        config.preset("multi", ray_count=2).validate()
    with pytest.raises(ValueError, match="ray_count"):
        dataclasses.replace(config.preset("push"), ray_count=30).validate()
    with pytest.raises(ValueError, match="fixed to the world body|no camera"):
        raycount.camera_rays(make_env(config.preset("reach")).mj_model, 4, 4, camera="nope")


def test_ray_count_and_the_visible_oracle_are_exclusive(env):
    from mjx_declutter import ddpg_her, perception
    with pytest.raises(ValueError, match="pick one"):
        perception.PerceptionLoop(env, ddpg_her.TrainConfig(num_envs=2),
                                  perception.PerceptionConfig(count_source="visible"))
