"""Occlusion as the camera sees it: rendered segmentation is the ground truth (render.BatchRenderer).

An object's *unoccluded* pixel count comes from rendering it alone, every other object moved under the
floor. `multi` must hide objects, its registered occluded objects must show less than alone and its
registered unoccluded one must not, and the denser layout must still start without interpenetration and
rest (MuJoCo C, which the MJX comparison in test_physics.py ties to MJX).
"""
import jax
import mujoco
import numpy as np
import pytest

from mjx_declutter import config, scene
from mjx_declutter.env import DeclutterEnv
from mjx_declutter.render import BatchRenderer, RenderConfig

N = 8  # scenes per preset


def _scenes(name, n=N, seed=0):
    env = DeclutterEnv(config.preset(name))
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(seed), n))
    return env, jax.device_get(states)


def _alone(env, states, b):
    """n_objects copies of scene b, copy i with every object but i parked under the floor."""
    n = env.n_objects
    one = jax.tree_util.tree_map(lambda x: np.repeat(np.asarray(x)[b:b + 1], n, 0), states)
    qpos = np.array(one.data.qpos)
    for i in range(n):
        for j in range(n):
            if j != i:
                qpos[i, env.ids.obj_qpos[j]:env.ids.obj_qpos[j] + 3] = (3.0 + 0.2 * j, 0.0, -5.0)
    return one.replace(data=one.data.replace(qpos=qpos))


@pytest.fixture(scope="module")
def multi():
    env, states = _scenes("multi")
    with BatchRenderer(env, RenderConfig()) as r:
        _, seg = r.render(states)
        shown = r.visible_pixels(seg)
        alone = np.stack([np.diag(r.visible_pixels(r.render(_alone(env, states, b))[1])) for b in range(N)])
    return env, states, shown, alone


def test_every_object_is_in_view_alone(multi):
    env, _, _, alone = multi
    # The camera frames every placement; a small object alone still covers ~150 px at 240x320.
    assert (alone > 50).all(), alone.min()


def test_multi_hides_objects(multi):
    env, _, shown, alone = multi
    hidden = (shown == 0).sum(1)
    mostly = (shown < 0.5 * alone).sum(1)
    assert (hidden >= 1).all(), f"fully hidden objects per scene: {hidden}"
    assert mostly.mean() >= 0.25 * env.n_objects, f"mostly hidden per scene: {mostly}"
    assert (shown <= alone).all()  # other objects only ever take pixels away


def test_registered_objects_occluded_as_labelled(multi):
    env, _, shown, alone = multi
    occ, reg = env.cfg.n_registered_occluded, env.n_registered
    assert occ >= 1 and reg > occ
    # Occluded: fewer pixels than alone (here: under half). Unoccluded: practically all of them.
    assert (shown[:, :occ] < alone[:, :occ]).all()
    assert (shown[:, :occ] < 0.5 * alone[:, :occ]).all(), shown[:, :occ] / alone[:, :occ]
    assert (shown[:, occ:reg] >= 0.9 * alone[:, occ:reg]).all(), shown[:, occ:reg] / alone[:, occ:reg]


def test_removing_the_top_reveals_the_registered_object(multi):
    """The arm's job in miniature: take a stack's top away and the occluded object under it shows."""
    env, states, shown, alone = multi
    stack = env.slots[0].stack
    top = [j for j, s in enumerate(env.slots) if s.stack == stack and s.role == "top"][0]
    qpos = np.array(states.data.qpos)
    qpos[:, env.ids.obj_qpos[top]:env.ids.obj_qpos[top] + 3] = (3.0, 0.0, -5.0)
    with BatchRenderer(env, RenderConfig()) as r:
        after = r.visible_pixels(r.render(states.replace(data=states.data.replace(qpos=qpos)))[1])
    assert (after[:, 0] > 0.5 * alone[:, 0]).all() and (after[:, 0] > shown[:, 0]).all()


def test_behind_objects_sit_in_the_stack_shadow(multi):
    env, states, shown, alone = multi
    behind = [(i, s.anchor) for i, s in enumerate(env.slots) if s.role == "behind"]
    assert len(behind) == env.cfg.n_behind >= 1
    pos = np.asarray(states.data.xpos[:, env.ids.obj_body])
    cam = scene.camera_pos()[:2]
    for i, k in behind:
        stack = [j for j, s in enumerate(env.slots) if s.stack == k]
        to_stack = pos[:, stack[0], :2] - cam
        to_obj = pos[:, i, :2] - cam
        # Farther from the camera than its stack, on (nearly) the same ray, and partly hidden.
        assert (np.linalg.norm(to_obj, axis=-1) > np.linalg.norm(to_stack, axis=-1) + 0.03).all()
        cos = (to_obj * to_stack).sum(-1) / np.linalg.norm(to_obj, axis=-1) / np.linalg.norm(to_stack, axis=-1)
        assert (cos > np.cos(np.radians(2.0))).all()
        assert (shown[:, i] < alone[:, i]).all()


@pytest.mark.parametrize("name", ["multi", "dense"])
def test_layout_starts_apart_and_rests(name):
    """No two objects interpenetrate at reset, and 2 s of zero action move none more than 1 mm (MuJoCo C)."""
    env, states = _scenes(name, n=3, seed=1)
    objects = set(env.ids.obj_geom.tolist())
    for b in range(3):
        m = mujoco.MjModel.from_xml_string(env.mjcf)
        d = mujoco.MjData(m)
        env.write_mujoco(jax.tree_util.tree_map(lambda x: x[b], states), m, d)
        pen = [c.dist for c in d.contact[:d.ncon] if c.geom1 in objects and c.geom2 in objects]
        assert min(pen + [0.0]) > -1e-4, f"{name} scene {b}: objects start {-min(pen) * 1e3:.2f} mm inside each other"
        p0 = d.xpos[env.ids.obj_body].copy()
        moved = 0.0
        for _ in range(int(round(2.0 / env.cfg.control_dt))):
            env.step_mujoco(m, d, np.zeros(4))
            moved = max(moved, np.abs(d.xpos[env.ids.obj_body] - p0).max())
        assert moved < 1e-3, f"{name} scene {b}: objects moved {moved * 1e3:.3f} mm over 2 s of zero action"
        half = np.asarray(scene.TABLE_HALF)
        assert (np.abs(p0[:, :2] - np.asarray(scene.TABLE_POS)) < half).all()
