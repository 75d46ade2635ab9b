"""Contour counting on synthetic edge maps with known numbers of separated, touching and nested shapes.

Shapes are drawn as 3-pixel outlines of probability 0.9 on a 0.05 background, the way HED draws object
boundaries. Every ring has an outer boundary and a hole, so "tree" (and "list") count two per ring.
"""
import cv2
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_declutter import contours as C

H, W = 240, 320
EDGE, BACKGROUND = 0.9, 0.05


def _canvas():
    return np.full((H, W), BACKGROUND, np.float32)


def separated():  # three rings far apart
    m = _canvas()
    for cx in (60, 160, 260):
        cv2.circle(m, (cx, 120), 30, EDGE, 3)
    return m


def touching():  # two squares sharing a side: one blob with two holes
    m = _canvas()
    cv2.rectangle(m, (60, 60), (140, 140), EDGE, 3)
    cv2.rectangle(m, (140, 60), (220, 140), EDGE, 3)
    return m


def nested():  # a ring inside a ring, and a square inside that: three concentric outlines
    m = _canvas()
    cv2.circle(m, (160, 120), 100, EDGE, 3)
    cv2.circle(m, (160, 120), 60, EDGE, 3)
    cv2.rectangle(m, (140, 100), (180, 140), EDGE, 3)
    return m


def with_gap():  # a ring with a 3-pixel cut: no hole until a close bridges the cut
    m = _canvas()
    cv2.circle(m, (160, 120), 50, EDGE, 3)
    m[119:122, 205:216] = BACKGROUND
    return m


@pytest.mark.parametrize("make, external, tree", [
    (separated, 3, 6),
    (touching, 1, 3),
    (nested, 1, 6),
    (with_gap, 1, 1),
])
def test_counts(make, external, tree):
    m = make()
    assert C.count_contours(m) == external  # the default config counts external contours
    assert C.count_contours(m, C.ContourConfig(mode="tree")) == tree
    assert C.count_contours(m, C.ContourConfig(mode="list")) == tree
    # ccomp keeps two levels: outer boundaries and their holes, the same count as tree here.
    assert C.count_contours(m, C.ContourConfig(mode="ccomp")) == tree


def test_batch_is_vectorised():
    maps = np.stack([separated(), touching(), nested(), _canvas()])
    np.testing.assert_array_equal(C.count_contours(maps), [3, 1, 1, 0])
    np.testing.assert_array_equal(C.count_contours(maps, C.ContourConfig(mode="tree")), [6, 3, 6, 0])
    counts = C.count_contours(maps)
    assert counts.dtype == np.int32 and counts.shape == (4,)
    assert C.count_contours(maps[0]).shape == ()
    # Device arrays and bfloat16 maps count the same.
    np.testing.assert_array_equal(C.count_contours(jnp.asarray(maps, jnp.bfloat16)), [3, 1, 1, 0])


def test_threshold_ignores_weak_edges():
    m = separated()
    cv2.circle(m, (160, 40), 15, 0.4, 3)  # a faint ring below the default threshold
    assert C.count_contours(m) == 3
    assert C.count_contours(m, C.ContourConfig(threshold=0.3)) == 4


def test_min_area_drops_specks_and_scales_with_size():
    m = separated()
    m[10:13, 10:13] = EDGE  # a 3x3 speck: contour area 4 px^2
    assert C.count_contours(m) == 3
    assert C.count_contours(m, C.ContourConfig(min_area=0)) == 4
    # At twice the size the same relative speck (6x6, area 25) stays below the scaled min_area (80).
    big = cv2.resize(m, (2 * W, 2 * H), interpolation=cv2.INTER_NEAREST)
    assert C.count_contours(big) == 3


def test_close_bridges_a_gap():
    cfg = C.ContourConfig(mode="tree")
    assert C.count_contours(with_gap(), cfg) == 1
    assert C.count_contours(with_gap(), C.ContourConfig(mode="tree", close=3)) == 1
    assert C.count_contours(with_gap(), C.ContourConfig(mode="tree", close=5)) == 2


def test_close_merges_near_shapes():
    m = _canvas()
    cv2.circle(m, (100, 120), 40, EDGE, 3)
    cv2.circle(m, (188, 120), 40, EDGE, 3)  # outlines 4 pixels apart
    assert C.count_contours(m) == 2
    assert C.count_contours(m, C.ContourConfig(close=5)) == 1


def test_thinning():
    m = _canvas()
    cv2.circle(m, (100, 120), 40, EDGE, 7)  # a thick ring
    cv2.line(m, (200, 60), (300, 200), EDGE, 7)  # and an open stroke
    mask = C.edge_masks(m, C.ContourConfig(thin=True))
    ring = mask[:, :160] > 0
    # One pixel wide: about one pixel per unit of circumference, far below the 7-pixel stroke's area.
    assert ring.sum() < 1.3 * 2 * np.pi * 40
    assert ring.sum() < (C.edge_masks(m)[:, :160] > 0).sum() / 4
    # Thinning keeps the topology: the ring stays closed (outer boundary + hole), the stroke one piece.
    for mode, n in (("tree", 3), ("external", 2)):
        assert C.count_contours(m, C.ContourConfig(mode=mode)) == n
        assert C.count_contours(m, C.ContourConfig(mode=mode, thin=True)) == n
    # The stroke's contour then encloses only its staircase steps, under one pixel per unit of length.
    stroke = [c for c in C.find_contours(m, C.ContourConfig(thin=True)) if c[:, 0, 0].min() > 160]
    assert len(stroke) == 1 and cv2.contourArea(stroke[0]) < np.hypot(100, 140)


def test_thin_keeps_connectivity():
    mask = np.zeros((40, 60), np.uint8)
    mask[10:30, 5:55] = 1  # a solid bar thins to a line, not to pieces
    out = C.thin(mask)
    n, _ = cv2.connectedComponents(out, connectivity=8)
    assert n == 2 and 0 < out.sum() < mask.sum() / 5


def test_find_contours_and_overlay():
    maps = np.stack([separated(), touching()])
    found = C.find_contours(maps)
    assert [len(f) for f in found] == [3, 1]
    imgs = np.zeros((2, H, W, 3), np.uint8)
    over = C.draw_overlay(imgs, found, color=(255, 0, 0), thickness=2)
    assert over.shape == imgs.shape and over.dtype == np.uint8
    red = (over[..., 0] == 255) & (over[..., 1] == 0)
    assert red[0, 120, 60 - 31] and not red[0, 120, 60]  # on the first ring's outline, not its centre
    assert not imgs.any()  # drawn on a copy
    grey = C.draw_overlay(maps[0], found[0])  # a single edge map draws as grey
    assert grey.shape == (H, W, 3) and grey[0, 0, 1] == round(BACKGROUND * 255)


@pytest.mark.parametrize("cfg, words", [
    (C.ContourConfig(threshold=1.5), "threshold"),
    (C.ContourConfig(mode="outer"), "mode"),
    (C.ContourConfig(close=-1), "close"),
    (C.ContourConfig(min_area=-1), "min_area"),
])
def test_bad_config(cfg, words):
    with pytest.raises(ValueError, match=words):
        C.count_contours(separated(), cfg)


@pytest.mark.parametrize("bad, words", [
    (np.zeros((2, 3, 4, 5), np.float32), "shape"),
    (np.zeros((4, 4), np.uint8), "float"),
])
def test_bad_maps(bad, words):
    with pytest.raises(ValueError, match=words):
        C.count_contours(bad)


def test_roi_drops_the_enclosing_outline():
    """A table outline around the objects hides them from an external count until the ROI cuts it away."""
    m = separated()
    cv2.rectangle(m, (10, 10), (W - 10, H - 10), EDGE, 3)  # the table's own edge
    assert C.count_contours(m) == 1
    roi = np.zeros((H, W), bool)
    roi[20:H - 20, 20:W - 20] = True
    assert C.count_contours(m, roi=roi) == 3
    np.testing.assert_array_equal(C.count_contours(np.stack([m, separated()]), roi=roi), [3, 3])
    with pytest.raises(ValueError, match="roi shape"):
        C.count_contours(m, roi=roi[:-1])


def test_bench_spearman_matches_scipy():
    """bench/contours_vs_visible.py's rank correlation (ties averaged) against SciPy's."""
    from conftest import load_bench
    from scipy import stats
    mod = load_bench("contours_vs_visible")
    rng = np.random.default_rng(0)
    x, y = rng.integers(0, 6, 40), rng.integers(0, 9, 40)  # many ties
    assert abs(mod.spearman(x, y) - stats.spearmanr(x, y).statistic) < 1e-12
    assert abs(mod.spearman(x, 2 * x + 1) - 1.0) < 1e-12
    assert np.isnan(mod.spearman(x, np.ones(40)))
