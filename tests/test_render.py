"""render.py against MuJoCo's own geometry: what the segmentation says is visible must follow the state."""
import jax
import numpy as np
import pytest

from mjx_declutter import config
from mjx_declutter.env import DeclutterEnv
from mjx_declutter.render import BatchRenderer, RenderConfig

H, W = 72, 96


@pytest.fixture(scope="module")
def env():
    return DeclutterEnv(config.preset("single"))


@pytest.fixture(scope="module")
def states(env):
    return jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(3), 2))


@pytest.fixture(scope="module")
def renderer(env):
    with BatchRenderer(env, RenderConfig(height=H, width=W)) as r:
        yield r


def _take(states, i):
    return jax.tree.map(lambda x: x[i : i + 1], states)


def test_shapes_and_ids(renderer, states, env):
    rgb, seg = renderer.render(states)
    assert rgb.shape == (2, H, W, 3) and rgb.dtype == np.uint8
    assert seg.shape == (2, H, W) and seg.dtype == np.int32
    assert seg.min() >= -1 and seg.max() < env.n_objects
    assert rgb.std() > 5  # a real image, not a blank buffer


def test_fresh_scene_objects_are_seen(renderer, states, env):
    _, seg = renderer.render(states)
    pix = renderer.visible_pixels(seg)
    assert pix.shape == (2, env.n_objects)
    # The table fills part of the image and objects lie on it: the free object is always in view.
    assert (pix.sum(axis=1) > 0).all()
    np.testing.assert_array_equal(renderer.visible_objects(seg), (pix >= renderer.min_pixels).sum(1))


def test_batch_member_equals_single_render(renderer, states):
    rgb, seg = renderer.render(states)
    rgb1, seg1 = renderer.render(_take(states, 1))
    np.testing.assert_array_equal(rgb[1], rgb1[0])
    np.testing.assert_array_equal(seg[1], seg1[0])
    assert not np.array_equal(rgb[0], rgb[1])  # two random scenes differ


def test_object_moved_out_of_view_disappears(renderer, states, env):
    one = _take(states, 0)
    _, seg = renderer.render(one)
    before = renderer.visible_pixels(seg)[0]
    # The free object: moving a stack top away would reveal the object it hides (test_occlusion.py).
    i = [k for k, s in enumerate(env.slots) if s.role == "free"][0]
    adr = int(env.mj_model.jnt_qposadr[env.mj_model.body_jntadr[env.ids.obj_body[i]]])
    qpos = one.data.qpos.at[0, adr : adr + 3].set(np.array([0.0, 0.0, -5.0]))  # under the floor
    moved = one.replace(data=one.data.replace(qpos=qpos))
    _, seg2 = renderer.render(moved)
    after = renderer.visible_pixels(seg2)[0]
    assert before[i] > 0 and after[i] == 0
    assert renderer.visible_objects(seg2)[0] == renderer.visible_objects(seg)[0] - (
        before[i] >= renderer.min_pixels)


def test_robot_is_hidden_only_when_asked(env, states):
    with BatchRenderer(env, RenderConfig(height=H, width=W, hide_robot=False)) as shown:
        rgb_robot, _ = shown.render(_take(states, 0))
    with BatchRenderer(env, RenderConfig(height=H, width=W)) as hidden:
        rgb_free, _ = hidden.render(_take(states, 0))
    # The arm stands at the far edge of the table, in the camera's view.
    assert (np.abs(rgb_robot.astype(int) - rgb_free.astype(int)).sum(-1) > 30).sum() > 20


def test_min_pixels_scales_with_area(env):
    small = BatchRenderer(env, RenderConfig(height=120, width=160))
    big = BatchRenderer(env, RenderConfig(height=480, width=640))
    try:
        assert big.min_pixels == pytest.approx(16 * small.min_pixels)
    finally:
        small.close()
        big.close()


def test_bad_camera_is_named(env):
    with pytest.raises(ValueError, match="no camera named 'nope'"):
        BatchRenderer(env, RenderConfig(camera="nope"))


def test_table_roi_is_the_table_top(env, renderer):
    """The ROI from the camera's pinhole lies on the table top's own pixels (MuJoCo's segmentation render)."""
    import mujoco
    roi = renderer.table_roi()
    assert roi.shape == (H, W) and roi.dtype == bool
    m = renderer.model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    with mujoco.Renderer(m, H, W) as r:
        r.enable_segmentation_rendering()
        opt = mujoco.MjvOption()
        opt.geomgroup[:] = 0
        opt.geomgroup[0] = 1  # the table (objects are parked below it in a fresh MjData)
        r.update_scene(d, camera=renderer.camera, scene_option=opt)
        ids = r.render()[..., 0]
    top = ids == m.geom("table_top").id
    assert roi.sum() > 0.2 * H * W  # the table fills a good part of the view
    assert top[roi].mean() > 0.99  # the ROI is on the table top
    assert roi.sum() > 0.6 * top.sum()  # and covers most of it, less the margin
