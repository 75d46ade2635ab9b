"""The 'mjx' renderer (render.MjxBatchRenderer, MJX's Warp ray tracer) against MuJoCo's EGL renderer.

The one-line errors run everywhere. The rest needs warp-lang (`pip install -e '.[warp]'`) and is skipped
without it; Warp runs its kernels on the CPU too (the first compile takes a few seconds, cached in ~/.cache/warp).
Both renderers see the same Warp-backend states, reset and stepped, at 72x96.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_declutter import config, depth_count, hed_flax, train
from mjx_declutter.env import DeclutterEnv
from mjx_declutter.perception import Perception, PerceptionConfig
from mjx_declutter.render import BatchRenderer, MjxBatchRenderer, RenderConfig, check_mjx_renderer

needs_warp = pytest.mark.skipif(not config.warp_installed(),
                                reason="warp-lang not installed (pip install -e '.[warp]')")

H, W = 72, 96
# Measured at 72x96 on `single` and `multi`, reset and after 3 control steps, robot hidden or shown (CPU, warp
# 1.18.0): mean abs RGB diff 2.7-3.5 (of 255) per image, 3.8-5.3% of pixels off by more than 30 (object and
# table edges: OpenGL multisamples, the ray tracer does not; soft shadow rims), segmentation equal on all but
# at most 1 pixel, visible pixels per object within 1, visible objects equal. HED contour counts are compared
# at the perception's 240x320, where they agreed on all 32 scenes tried (8 each of single and multi, reset and
# stepped); at 72x96, below HED's working size, the edge difference changes 3 counts in 4 (docs/perception.md).
# On an H100 (CUDA, same warp), the reset scenes gave mean abs diff 2.69/2.72, 3.8% of pixels off by more than 30,
# and segmentation equal on 100% and 99.90% of pixels (7 of 6,912 differ, against at most 1 on the CPU), so the
# segmentation bound is 0.998 (13 pixels) on both; visible objects must still be equal. The differing pixels lie
# on object rims, so one object's visible pixels may move by as many: on the H100 (session 7), reset and stepped,
# robot hidden or shown, one object of the second scene gave 54 (EGL) against 59-60 (mjx), the others within 2.
MAD_TOL = 4.5  # mean abs diff per image, of 255
EDGE_TOL = 0.08  # share of pixels differing by more than 30 in some channel
SEG_TOL = 0.998  # share of pixels showing the same object (or none)
PIXEL_TOL = 8  # visible pixels per object (CPU: 1; H100: 6)


def _one_line(excinfo, text):
    msg = str(excinfo.value)
    assert text in msg and "\n" not in msg, msg


# ------------------------------------------------------------------ everywhere: the one-line errors
def test_mjx_renderer_needs_the_warp_backend():
    env = DeclutterEnv(config.preset("single"))  # impl jax
    with pytest.raises(ValueError) as e:
        check_mjx_renderer(env.impl)
    _one_line(e, "renderer 'mjx' needs the Warp backend (--impl warp), got impl 'jax'")
    with pytest.raises(ValueError) as e:
        MjxBatchRenderer(env, RenderConfig(H, W))
    _one_line(e, "renderer 'mjx' needs the Warp backend")
    with pytest.raises(ValueError) as e:  # before the HED weights are read
        Perception(env, PerceptionConfig(render_height=H, render_width=W, renderer="mjx"), params={})
    _one_line(e, "renderer 'mjx' needs the Warp backend")


def test_mjx_renderer_needs_warp_lang(monkeypatch):
    monkeypatch.setattr(config, "warp_installed", lambda: False)
    with pytest.raises(ValueError) as e:
        check_mjx_renderer("warp")
    _one_line(e, "renderer 'mjx' needs warp-lang: pip install 'mjx-declutter[warp]'")


def test_unknown_renderer_is_refused():
    with pytest.raises(ValueError, match="renderer must be one of"):
        PerceptionConfig(renderer="vulkan").validate()


def test_train_refuses_mjx_renderer_without_warp(capsys, tmp_path):
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        train.main(["--renderer", "mjx", "--impl", "jax", "--logdir", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1, err
    assert err.startswith("mjx_declutter.train: error: --renderer 'mjx' needs the Warp backend "
                          "(--impl warp), got --impl 'jax'"), err


# ------------------------------------------------------------------ warp-lang: agreement with EGL
@pytest.fixture(scope="module")
def env():
    return DeclutterEnv(config.preset("single", impl="warp"), num_envs=2)


@pytest.fixture(scope="module")
def states(env):
    """Reset states and the same scenes after 3 control steps (the arm moved, objects settled)."""
    reset = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(3), 2))
    step = jax.jit(jax.vmap(env.step))
    stepped = reset
    for _ in range(3):
        stepped = step(stepped, jnp.tile(jnp.array([[0.6, -0.4, -1.0, 0.5]]), (2, 1)))
    return {"reset": reset, "stepped": stepped}


def _both(env, states, hide_robot=True):
    cfg = RenderConfig(H, W, hide_robot=hide_robot)
    with BatchRenderer(env, cfg) as egl:
        rgb_e, seg_e = egl.render(states)
    mjx_r = MjxBatchRenderer(env, cfg)
    rgb_m, seg_m = mjx_r.render(states)
    return egl, mjx_r, (rgb_e, seg_e), (rgb_m, seg_m)


def _assert_agree(egl, mjx_r, out_e, out_m):
    (rgb_e, seg_e), (rgb_m, seg_m) = out_e, out_m
    assert rgb_m.shape == rgb_e.shape and rgb_m.dtype == np.uint8
    assert seg_m.shape == seg_e.shape and seg_m.dtype == np.int32
    diff = np.abs(rgb_e.astype(int) - rgb_m.astype(int))
    mad = diff.mean(axis=(1, 2, 3))
    edge = (diff.max(-1) > 30).mean(axis=(1, 2))
    print(f"mean abs diff {mad.round(3)}, share > 30 {edge.round(4)}, seg {(seg_e == seg_m).mean((1, 2))}")
    assert (mad < MAD_TOL).all(), mad
    assert (edge < EDGE_TOL).all(), edge
    assert ((seg_e == seg_m).mean(axis=(1, 2)) > SEG_TOL).all()
    assert np.abs(egl.visible_pixels(seg_e) - mjx_r.visible_pixels(seg_m)).max() <= PIXEL_TOL
    np.testing.assert_array_equal(mjx_r.visible_objects(seg_m), egl.visible_objects(seg_e))


@needs_warp
@pytest.mark.parametrize("which", ["reset", "stepped"])
def test_images_and_visible_objects_agree(env, states, which):
    egl, mjx_r, out_e, out_m = _both(env, states[which])
    _assert_agree(egl, mjx_r, out_e, out_m)
    assert (egl.visible_objects(out_e[1]) > 0).all()
    np.testing.assert_array_equal(mjx_r.table_roi(), egl.table_roi())


@needs_warp
def test_depth_agrees_with_egl(env, states):
    """Both renderers' depth is metres along the optical axis: on this CPU (Warp 1.18.0) within 1e-6 m on 99% of
    the pixels that show the same object, at most 1.1 mm at object rims; the depth counts then agree."""
    for which in ("reset", "stepped"):
        with BatchRenderer(env, RenderConfig(H, W)) as egl:
            _, seg_e, d_e = egl.render_rgbd(states[which])
            plane, roi = depth_count.table_depth(egl.model, egl.camera, H, W), egl.table_roi()
        mjx_r = MjxBatchRenderer(env, RenderConfig(H, W))
        rgb_m, seg_m, d_m = mjx_r.render_rgbd(states[which])
        np.testing.assert_array_equal(rgb_m, mjx_r.render(states[which])[0])  # the same image as without depth
        err = np.abs(d_m - d_e)[seg_e == seg_m]
        assert np.percentile(err, 99) < 1e-5 and err.max() < 5e-3, (np.percentile(err, 99), err.max())
        for source in depth_count.SOURCES:
            np.testing.assert_array_equal(depth_count.count(source, d_m, plane, roi),
                                          depth_count.count(source, d_e, plane, roi))


@needs_warp
def test_robot_is_hidden_only_when_asked(env, states):
    egl, mjx_r, out_e, shown = _both(env, states["stepped"], hide_robot=False)
    _assert_agree(egl, mjx_r, out_e, shown)
    hidden, _ = MjxBatchRenderer(env, RenderConfig(H, W)).render(states["stepped"])
    assert (np.abs(shown[0].astype(int) - hidden.astype(int)).sum(-1) > 30).sum() > 20  # the arm is in view


@needs_warp
def test_unbatched_state_equals_batch_member(env, states):
    r = MjxBatchRenderer(env, RenderConfig(H, W))
    rgb, seg = r.render(states["stepped"])
    one = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(3), 2)[1])  # unbatched: the second scene
    rgb1, seg1 = r.render(one)
    rgb_r, seg_r = r.render(states["reset"])
    assert rgb1.shape == (1, H, W, 3) and seg1.shape == (1, H, W)
    np.testing.assert_array_equal(rgb1[0], rgb_r[1])
    np.testing.assert_array_equal(seg1[0], seg_r[1])
    assert not np.array_equal(rgb[0], rgb[1])


@needs_warp
def test_contour_counts_agree(env, states):
    params = hed_flax.load_params()
    counts = {}
    for name in ("egl", "mjx"):  # at the default 240x320
        p = Perception(env, PerceptionConfig(renderer=name, hed_dtype="float32"), params)
        try:
            m = p.measure(states["stepped"])
        finally:
            p.close()
        counts[name] = (m.counts, m.visible)
    np.testing.assert_array_equal(counts["mjx"][0], counts["egl"][0])
    np.testing.assert_array_equal(counts["mjx"][1], counts["egl"][1])


@needs_warp
def test_a_randomised_look_renders_alike_in_both():
    """--randomize full (lights, materials, camera jitter) through both renderers: the same agreement as the asset
    files' look, and unlike it."""
    import dataclasses
    env = DeclutterEnv(dataclasses.replace(config.preset("single", impl="warp"), randomize="full"), num_envs=2)
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(3), 2))
    egl, mjx_r, out_e, out_m = _both(env, states)
    _assert_agree(egl, mjx_r, out_e, out_m)
    plain = DeclutterEnv(config.preset("single", impl="warp"), num_envs=2)
    rgb_plain, _ = MjxBatchRenderer(plain, RenderConfig(H, W)).render(jax.jit(jax.vmap(plain.reset))(
        jax.random.split(jax.random.PRNGKey(3), 2)))
    assert (np.abs(out_m[0].astype(int) - rgb_plain).mean(axis=(1, 2, 3)) > 2).all()
