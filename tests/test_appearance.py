"""appearance.py: domain randomisation of lights, materials and camera. A key's scene is the same at every level;
the look stays inside its bounds; MuJoCo C's own kinematics of write_mujoco's model gives the camera and light
poses the MJX renderer is handed; and the EGL renderer shows it (light changes pixels, not segmentations)."""
import dataclasses

import jax
import mujoco
import numpy as np
import pytest

from mjx_declutter import appearance, config
from mjx_declutter.env import make_env
from mjx_declutter.render import BatchRenderer, RenderConfig

KEYS = jax.random.split(jax.random.PRNGKey(11), 3)


@pytest.fixture(scope="module")
def envs():
    base = config.preset("single")
    return {level: make_env(dataclasses.replace(base, randomize=level)) for level in config.RANDOMIZE}


@pytest.fixture(scope="module")
def states(envs):
    return {level: jax.jit(jax.vmap(env.reset))(KEYS) for level, env in envs.items()}


def test_every_level_keeps_the_keys_scene(states):
    assert "look" not in states["none"].info
    for level in ("light", "full"):
        for name in ("scene", "goal"):
            for a, b in zip(jax.tree.leaves(states["none"].info[name]), jax.tree.leaves(states[level].info[name])):
                np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(states["none"].data.qpos, states[level].data.qpos)
        for a, b in zip(jax.tree.leaves(states["none"].obs), jax.tree.leaves(states[level].obs)):
            np.testing.assert_array_equal(a, b)
    assert set(states["light"].info["look"]) == {"light_dir", "light_diffuse", "light_ambient"}
    assert set(states["full"].info["look"]) == {"light_dir", "light_diffuse", "light_ambient", "mat_rgba", "cam_pos",
                                                "cam_quat"}


def test_the_look_stays_in_its_bounds_and_follows_the_key(envs, states):
    m = envs["full"].mj_model
    look = jax.device_get(states["full"].info["look"])
    base_dir = m.light_dir / np.linalg.norm(m.light_dir, axis=-1, keepdims=True)
    tilt = np.arccos(np.clip(np.einsum("kni,ni->kn", look["light_dir"], base_dir), -1, 1))
    assert (tilt <= appearance.LIGHT_TILT + 1e-5).all() and np.allclose(np.linalg.norm(look["light_dir"], axis=-1), 1)
    gain = look["light_diffuse"] / m.light_diffuse
    assert ((gain >= appearance.LIGHT_GAIN[0] - 1e-6) & (gain <= appearance.LIGHT_GAIN[1] + 1e-6)).all()
    assert ((look["light_ambient"] >= 0) & (look["light_ambient"] <= appearance.AMBIENT[1])).all()
    cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "scene_cam")
    assert (np.abs(look["cam_pos"] - m.cam_pos[cam]) <= appearance.CAMERA_SHIFT + 1e-6).all()
    turn = 2 * np.arccos(np.clip(np.abs(look["cam_quat"] @ m.cam_quat[cam]) / np.linalg.norm(look["cam_quat"], axis=-1),
                                 -1, 1))
    assert (turn <= appearance.CAMERA_TURN + 1e-4).all() and (turn > 0).all()
    assert ((look["mat_rgba"] >= 0) & (look["mat_rgba"] <= 1)).all()
    assert not np.allclose(look["light_dir"][0], look["light_dir"][1])  # each env its own
    again = jax.device_get(jax.jit(jax.vmap(envs["full"].reset))(KEYS).info["look"])
    for k in look:
        np.testing.assert_array_equal(look[k], again[k])


def test_mjx_camera_and_light_poses_are_mujoco_cs(envs, states):
    """The poses the MJX ray tracer is given for a look equal those MuJoCo C's mj_forward computes from the model
    write_mujoco edits (cam_quat -> cam_xmat, light_dir -> light_xdir) for the EGL renderer."""
    env = envs["full"]
    model = mujoco.MjModel.from_xml_string(env.mjcf)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    static = (data.cam_xpos.copy(), data.cam_xmat.reshape(-1, 3, 3).copy(), data.light_xpos.copy(),
              data.light_xdir.copy())
    for i in range(len(KEYS)):
        state_i = jax.tree.map(lambda x: np.asarray(x)[i], states["full"])
        env.write_mujoco(state_i, model, data)  # runs mj_forward
        poses = env.look.mjx_camera_light(state_i.info["look"], *static)
        for got, want in zip(poses, (data.cam_xpos, data.cam_xmat.reshape(-1, 3, 3), data.light_xpos,
                                     data.light_xdir)):
            np.testing.assert_allclose(np.asarray(got), want, atol=2e-6)
        assert not np.allclose(data.cam_xpos, static[0])  # the camera did move
        mjx_model = env.look.mjx_model(env.mx, state_i.info["look"])
        np.testing.assert_allclose(np.asarray(mjx_model.light_diffuse), model.light_diffuse, rtol=1e-6)
        np.testing.assert_allclose(np.asarray(mjx_model.mat_rgba), model.mat_rgba, rtol=1e-6)


def test_the_egl_renderer_shows_the_look(envs, states):
    cfg = RenderConfig(60, 80)
    out = {}
    for level in config.RANDOMIZE:
        with BatchRenderer(envs[level], cfg) as r:
            out[level] = r.render(states[level])
            np.testing.assert_array_equal(r.render(states[level])[0], out[level][0])  # a look renders the same twice
    rgb0, seg0 = out["none"]
    np.testing.assert_array_equal(out["light"][1], seg0)  # light moves no geometry
    for level in ("light", "full"):
        diff = np.abs(out[level][0].astype(int) - rgb0).mean(axis=(1, 2, 3))
        assert (diff > 2).all(), (level, diff)
    assert (out["full"][1] != seg0).any()  # the camera moved
