"""Depth counts (depth_count.py): MuJoCo's depth render against the pinhole's table plane, hand-built depth images
with known answers, and rendered scenes against the segmentation's visible objects."""
import jax
import numpy as np
import pytest

from mjx_declutter import config, depth_count
from mjx_declutter.env import DeclutterEnv
from mjx_declutter.render import BatchRenderer, RenderConfig

H, W = 240, 320


@pytest.fixture(scope="module")
def rendered():
    env = DeclutterEnv(config.preset("multi"), num_envs=6)
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(3), 6))
    with BatchRenderer(env, RenderConfig(H, W)) as r:
        rgb, seg, depth = r.render_rgbd(states)
        plain_rgb, plain_seg = r.render(states)
        plane = depth_count.table_depth(r.model, r.camera, H, W)
        yield dict(rgb=rgb, seg=seg, depth=depth, plain_rgb=plain_rgb, plain_seg=plain_seg, plane=plane,
                   roi=r.table_roi(), visible=r.visible_objects(seg))


def test_depth_render_meets_the_table_plane(rendered):
    """Where the table top shows (segmentation: no object), MuJoCo's depth is the pinhole's plane depth: both
    measure metres along the optical axis from the same camera."""
    table = rendered["roi"] & (rendered["seg"] == -1)
    assert table.sum() > 0.3 * rendered["roi"].sum() * len(table)
    err = np.abs(rendered["depth"] - rendered["plane"])[table]
    assert err.max() < 1e-4, err.max()
    # objects stand on it: none of their pixels lies behind the plane, and all but the feet of their faces lie
    # nearer than the rise that depth_count takes for an object's
    rise = (rendered["plane"] - rendered["depth"])[rendered["roi"] & (rendered["seg"] >= 0)]
    assert rise.min() > -1e-4 and (rise > depth_count.DepthConfig().rise).mean() > 0.95, np.percentile(rise, 5)


def test_rgbd_renders_what_render_does(rendered):
    np.testing.assert_array_equal(rendered["rgb"], rendered["plain_rgb"])
    np.testing.assert_array_equal(rendered["seg"], rendered["plain_seg"])


def _table(h=60, w=80):
    plane = np.full((h, w), 1.0, np.float32)
    return plane, plane.copy(), np.ones((h, w), bool)


def test_hand_built_depth_images():
    """Boxes 5 cm nearer than the table: apart, on top of each other, touching at one depth, and too small."""
    plane, apart, roi = _table()
    apart[10:25, 10:25] = apart[10:25, 40:60] = 0.95
    stacked = plane.copy()
    stacked[10:40, 10:50] = 0.95
    stacked[18:30, 20:35] = 0.90  # a box on the box: a 5 cm step inside its outline
    touching = plane.copy()
    touching[10:30, 10:30] = touching[10:30, 30:50] = 0.95
    speck = plane.copy()
    speck[5:7, 5:7] = 0.9  # 4 px: over min_area's 1.25 px at 60x80 (20 at 240x320), under 5 px
    images = np.stack([apart, stacked, touching, plane])
    np.testing.assert_array_equal(depth_count.count_regions(images, plane, roi), [2, 2, 1, 0])
    # external contours of the edge map: one per object group, as HED's external count (a stack is one outline)
    np.testing.assert_array_equal(depth_count.count_edges(images, plane, roi), [2, 1, 1, 0])
    big = depth_count.DepthConfig(min_area=5 * 240 * 320 / (60 * 80))  # 5 px at 60x80
    assert depth_count.count_regions(speck, plane, roi, big) == 0
    assert depth_count.count_regions(speck, plane, roi) == 1
    # outside the region of interest nothing counts
    assert depth_count.count_regions(apart, plane, np.zeros_like(roi)) == 0
    labels = depth_count.region_labels(apart, plane, roi)[0]
    assert sorted(np.unique(labels)) == [0, 1, 2] and (labels[10:25, 10:25] > 0).all()


def test_a_near_cut_keeps_a_sliver_behind_a_nearer_box():
    """A box 5 cm nearer hides all but a 1-px column of the box behind it. Cutting both sides of the step (the
    default) or the far side erases the sliver; cutting the near side keeps it and still parts the two. A box on
    a box parts under every cut."""
    plane, behind, roi = _table()
    behind[10:30, 10:40] = 0.95
    behind[10:30, 11:40] = 0.90  # column 10 of the far box shows
    stacked = plane.copy()
    stacked[10:40, 10:50] = 0.95
    stacked[18:30, 20:35] = 0.90
    counts = {cut: list(depth_count.count_regions(np.stack([behind, stacked]), plane, roi,
                                                  depth_count.DepthConfig(cut=cut)))
              for cut in depth_count.CUTS}
    assert counts == {"both": [1, 2], "near": [2, 2], "far": [1, 2]}
    labels = depth_count.region_labels(behind, plane, roi, depth_count.DepthConfig(cut="near"))[0]
    assert len(np.unique(labels[10:30, 10])) == 1 and labels[15, 10] != labels[15, 20] > 0  # the sliver is whole
    with pytest.raises(ValueError, match="depth cut must be one of"):
        depth_count.DepthConfig(cut="left").validate()


def test_a_colour_step_parts_touching_objects_of_two_hues():
    """The RGB-D count (DepthConfig.colour): two boxes touching at one depth are one depth region; a red one
    beside a green one are two with the colour step, a box whose halves differ only in brightness (a lit and a
    shaded face) stays one, and the count asks for the RGB images it reads."""
    plane, touching, roi = _table()
    touching[10:30, 10:30] = touching[10:30, 30:50] = 0.95
    rgb = np.full((60, 80, 3), 128, np.uint8)
    two = rgb.copy()
    two[10:30, 10:30], two[10:30, 30:50] = (200, 40, 40), (40, 200, 40)
    shaded = rgb.copy()
    shaded[10:30, 10:30], shaded[10:30, 30:50] = (200, 40, 40), (100, 20, 20)
    cut = depth_count.DepthConfig(colour=0.05)
    images, colours = np.stack([touching] * 3), np.stack([two, shaded, rgb])
    assert list(depth_count.count_regions(images, plane, roi)) == [1, 1, 1]
    assert list(depth_count.count_regions(images, plane, roi, cut, colours)) == [2, 1, 1]
    assert depth_count.count_regions(touching, plane, roi, cut, two) == 2  # one image, 0-d
    assert list(depth_count.count("regions", images, plane, roi, cut, colours)) == [2, 1, 1]
    with pytest.raises(ValueError, match="needs the RGB images"):
        depth_count.count_regions(images, plane, roi, cut)
    with pytest.raises(ValueError, match="do not match the depth images"):
        depth_count.count_regions(images, plane, roi, cut, colours[:2])
    with pytest.raises(ValueError, match="colour must be finite and >= 0"):
        depth_count.DepthConfig(colour=-1.0).validate()


def test_regions_follow_the_visible_objects(rendered):
    """On rendered multi scenes at 240x320 the region count is near the segmentation's visible objects (objects
    that touch at one depth merge, so it may fall short; 16 scenes of another key: mean |error| 0.19)."""
    regions = depth_count.count_regions(rendered["depth"], rendered["plane"], rendered["roi"])
    err = regions - rendered["visible"]
    assert np.abs(err).mean() <= 0.5 and np.abs(err).max() <= 2, (regions, rendered["visible"])


@pytest.mark.parametrize("field,value", [("rise", -0.01), ("jump", float("nan")), ("min_area", -1.0)])
def test_bad_config_is_one_line(field, value):
    plane, depth, roi = _table()
    with pytest.raises(ValueError, match=f"depth {field} must be finite and >= 0"):
        depth_count.count_regions(depth, plane, roi, depth_count.DepthConfig(**{field: value}))
    with pytest.raises(ValueError, match="depth count source must be one of"):
        depth_count.count("blobs", depth, plane, roi)


def test_a_camera_off_its_calibration_is_refitted():
    """The table seen 1.5 cm nearer at the top of the image and 1 cm farther at its bottom than the calibration
    says (a jittered camera): without the refit the near part of the table counts as an object; with it, two."""
    plane, _, roi = _table()
    h, w = plane.shape
    v = np.mgrid[0:h, 0:w][0] / h
    seen = (1.0 / (1.0 / plane + 0.015 - 0.025 * v)).astype(np.float32)  # an affine error in inverse depth
    depth = seen.copy()
    depth[10:25, 10:25] -= 0.05
    depth[30:45, 40:60] -= 0.05
    np.testing.assert_allclose(depth_count.table_seen(depth, plane, roi), seen, atol=1e-5)
    assert depth_count.count_regions(depth, plane, roi) == 2
    stiff = depth_count.DepthConfig(refit=False)
    assert depth_count.count_regions(depth, plane, roi, stiff) != 2
