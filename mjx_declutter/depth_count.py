"""Object counts from the scene camera's depth image (host side): camera-only count sources beside HED's contours.

A Fetch head camera is RGB-D, and depth separates what colour edges blur: an object stands above the table,
and a surface in front of another ends in a step of depth. Two counts, both from the depth image and the static
camera's calibration alone (its pinhole, camera.pinhole: what a calibrated real camera knows), never from
segmentation, ray casts or object poses:

- ``regions``: pixels nearer than the table top by more than ``rise`` are objects (the plane is the calibrated
  one, refitted to the image's table pixels, ``table_seen``); cutting that mask
  along depth steps larger than ``jump`` leaves one region per visible surface group; regions of at least
  ``min_area`` are counted. Stacked objects part at the step between them; objects that touch at one depth
  merge, as their contours do in HED's map.
- ``edges``: the depth steps and the objects' outline on the table as an edge map, counted by contours.py's
  rule (external contours inside the table-top ROI): HED's pipeline with depth edges in place of HED's.

``DepthConfig.cut`` says which side of a depth step is cut away, and with ``DepthConfig.colour`` both counts
also cut where the chromaticity of the RGB image steps between neighbouring object pixels: the RGB-D count,
in which objects of two hues that touch at one depth part too. bench/depth_misses.py measures what each does.

NOT jittable (OpenCV): it runs on the host, where the contour count runs. Depth is MuJoCo's (render.py
``render_rgbd``): metres along the optical axis, which tests/test_depth_count.py checks against the table
plane of the pinhole.
"""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from mjx_declutter import contours, scene
from mjx_declutter.camera import REF_AREA, pinhole

SOURCES = ("regions", "edges")
CUTS = ("both", "near", "far")  # DepthConfig.cut


@dataclasses.dataclass(frozen=True)
class DepthConfig:
    """How a depth image becomes a count. The defaults are stated at 240x320 and for this scene's objects (the
    smallest stands 5 cm, which the 45° camera sees as a 3.5 cm step)."""
    rise: float = 0.01  # metres nearer than the table plane for a pixel to be an object's (sensor noise, a
    #                     thin mat: well under any object's 3.5 cm)
    jump: float = 0.015  # metres of depth between neighbouring pixels that separate two surfaces
    min_area: float = 20.0  # px^2 at 240x320 (scaled with H*W): the smallest region or contour counted
    refit: bool = True  # fit the table plane to each image (table_seen): calibration errors, a jittered camera
    cut: str = "both"  # which pixels of a depth step are cut: "both" sides, or only the "near" one (a sliver
    #                    of an object peeking out from behind a nearer one keeps its pixels; the nearer loses its
    #                    rim) or only the "far" one
    colour: float | None = None  # chromaticity step (r, g, b over their sum) between neighbouring object pixels
    #                              that also separates two surfaces: the RGB-D count (needs the RGB image); None:
    #                              depth alone. Chromaticity, not brightness: one object's lit and shaded faces
    #                              keep their hue.

    def validate(self) -> "DepthConfig":
        for name in ("rise", "jump", "min_area", *(("colour",) if self.colour is not None else ())):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"depth {name} must be finite and >= 0, got {value}")
        if self.cut not in CUTS:
            raise ValueError(f"depth cut must be one of {CUTS}, got {self.cut!r}")
        return self


# The config bench/tune_depth_count.py chose on training scenes in session 29 (a 1 cm step, 10 px regions, the near
# side of a step cut, so that a sliver of an object behind another keeps its pixels): held-out rho 0.705
# [0.630, 0.776] against the defaults' 0.646 [0.563, 0.724] (bench/RESULTS.md). perception's depth_regions_fine.
FINE = DepthConfig(jump=0.01, min_area=10.0, cut="near")


def table_depth(model, camera: int, height: int, width: int) -> np.ndarray:
    """float32 (H, W): the depth (along the optical axis) of the table-top plane seen at each pixel's centre, inf
    where the pixel's ray never meets it. The plane, not the table: outside the top, mask with render.table_roi."""
    pos, rot, f = pinhole(model, camera, height)
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    ray = np.stack([(u - width / 2) / f, -(v - height / 2) / f, -np.ones_like(u)], -1) @ rot.T  # unit depth
    with np.errstate(divide="ignore"):
        t = (scene.TABLE_TOP - pos[2]) / ray[..., 2]
    return np.where(t > 0, t, np.inf).astype(np.float32)


def table_seen(d: np.ndarray, plane: np.ndarray, roi: np.ndarray, bands=(0.03, 0.01)) -> np.ndarray:
    """The table plane one depth image shows: the calibrated ``plane`` corrected by an affine fit in inverse depth
    (a plane's inverse depth is affine in pixel coordinates, so the fit is exact for any camera error) over the
    ROI pixels within each of ``bands`` metres of the current estimate (objects stand nearer; the first band
    admits a camera a few centimetres off, the next ones tighten). The calibrated plane where too few pixels fit."""
    h, w = d.shape
    v, u = np.mgrid[0:h, 0:w]
    design = np.stack([np.ones(h * w), u.ravel() / w, v.ravel() / h], 1)
    inv0 = np.where(np.isfinite(plane), 1.0 / plane, 0.0).ravel()
    seen = plane.astype(np.float64)
    for band in bands:
        fit = (roi & np.isfinite(seen) & (np.abs(d - seen) < band)).ravel()
        if fit.sum() < 100:
            break
        coef, *_ = np.linalg.lstsq(design[fit], 1.0 / d.ravel()[fit] - inv0[fit], rcond=None)
        with np.errstate(divide="ignore"):
            seen = np.where(np.isfinite(plane), 1.0 / (inv0 + design @ coef).reshape(h, w), np.inf)
    return seen.astype(np.float32)


def _batch(depth) -> tuple[np.ndarray, bool]:
    depth = np.asarray(depth, np.float32)
    if depth.ndim not in (2, 3) or 0 in depth.shape:
        raise ValueError(f"depth images must have shape (N, H, W) or (H, W), got {depth.shape}")
    return (depth[None], True) if depth.ndim == 2 else (depth, False)


def _spread(x: np.ndarray, objects: np.ndarray, side: str = "both") -> np.ndarray:
    """float32 (H, W): the range of ``x`` (H, W) over the object pixels of each pixel's 3x3 neighbourhood; for
    ``side`` "near" how far the pixel's own value lies below the highest of them (the near side of a depth
    step), for "far" how far above the lowest."""
    k = np.ones((3, 3), np.uint8)
    high = x if side == "far" else cv2.dilate(np.where(objects, x, -1e3).astype(np.float32), k)  # in (-1e3, 1e3)
    low = x if side == "near" else cv2.erode(np.where(objects, x, 1e3).astype(np.float32), k)
    return high - low


def _parts(d: np.ndarray, plane: np.ndarray, roi: np.ndarray, cfg: DepthConfig, rgb: np.ndarray | None = None):
    """uint8 (H, W) masks of one image: the object pixels inside the ROI, and those of them at a step between two
    surfaces: the depth range over the object pixels of their 3x3 neighbourhood exceeds ``jump`` (with ``cut``
    "near" or "far", only the pixels on that side of it: one side suffices, since every such pixel 4-adjacent
    to the other side is cut, so no 4-connected region crosses the step), or with ``colour`` the range of a
    chromaticity channel of ``rgb`` exceeds that. An object's outline against the table is no step, so a small
    object keeps its pixels."""
    if cfg.refit:
        plane = table_seen(d, plane, roi)
    objects = ((plane - d) > cfg.rise) & roi
    steps = objects & (_spread(d, objects, cfg.cut) > cfg.jump)
    if cfg.colour is not None:
        c = np.asarray(rgb, np.float32)
        chroma = c / np.maximum(c.sum(-1, keepdims=True), 1.0)
        steps |= objects & (np.max([_spread(chroma[..., i], objects) for i in range(3)], 0) > cfg.colour)
    return objects.astype(np.uint8), steps.astype(np.uint8)


def _colours(rgb, batch: np.ndarray, cfg: DepthConfig) -> list:
    """Per depth image, its RGB image where ``cfg.colour`` reads one (uint8 (N, H, W, 3), as rendered), else None."""
    if cfg.colour is None:
        return [None] * len(batch)
    if rgb is None:
        raise ValueError("a depth count with a colour step needs the RGB images (rgb=)")
    rgb = np.asarray(rgb).reshape(-1, *np.shape(rgb)[-3:])
    if rgb.shape != (*batch.shape, 3):
        raise ValueError(f"RGB images {rgb.shape} do not match the depth images {batch.shape}")
    return list(rgb)


def region_labels(depth, plane, roi, cfg: DepthConfig = DepthConfig(), rgb=None) -> list[np.ndarray]:
    """Per image, int32 (H, W) labels of the counted regions (0: none), 1..k in no particular order. ``rgb``
    (N, H, W, 3): the colour images, read where ``cfg.colour`` is set."""
    cfg.validate()
    batch, _ = _batch(depth)
    min_area = cfg.min_area * batch.shape[1] * batch.shape[2] / REF_AREA
    out = []
    for d, c in zip(batch, _colours(rgb, batch, cfg)):
        objects, steps = _parts(d, plane, roi, cfg, c)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(objects & (1 - steps), connectivity=4)
        keep = np.zeros(n, np.int32)
        big = np.flatnonzero(stats[1:, cv2.CC_STAT_AREA] >= min_area) + 1
        keep[big] = np.arange(1, len(big) + 1)
        out.append(keep[labels])
    return out


def count_regions(depth, plane, roi, cfg: DepthConfig = DepthConfig(), rgb=None) -> np.ndarray:
    """Depth images (N, H, W) -> int32 region counts (N,); a (H, W) image gives a 0-d count."""
    counts = np.asarray([int(lab.max()) for lab in region_labels(depth, plane, roi, cfg, rgb)], np.int32)
    return counts[0] if np.ndim(depth) == 2 else counts


def edge_maps(depth, plane, roi, cfg: DepthConfig = DepthConfig(), rgb=None) -> np.ndarray:
    """float32 (N, H, W) 0/1 maps of depth steps and the objects' outlines on the table: what contours.py counts."""
    cfg.validate()
    batch, added = _batch(depth)
    k = np.ones((3, 3), np.uint8)
    maps = np.empty(batch.shape, np.float32)
    for i, (d, c) in enumerate(zip(batch, _colours(rgb, batch, cfg))):
        objects, steps = _parts(d, plane, roi, cfg, c)
        maps[i] = steps | (cv2.dilate(objects, k) - objects)  # steps, and the ring just outside each object
    return maps[0] if added else maps


def count_edges(depth, plane, roi, cfg: DepthConfig = DepthConfig(), rgb=None) -> np.ndarray:
    """Depth images -> int32 counts of external contours of their edge maps inside the ROI (contours.py's rule)."""
    rule = contours.ContourConfig(threshold=0.5, min_area=cfg.min_area, mode="external")
    return contours.count_contours(edge_maps(depth, plane, roi, cfg, rgb), rule, roi)


def count(source: str, depth, plane, roi, cfg: DepthConfig = DepthConfig(), rgb=None) -> np.ndarray:
    """The count of ``source`` (one of SOURCES) for depth images (N, H, W), and their RGB images where
    ``cfg.colour`` reads them."""
    if source not in SOURCES:
        raise ValueError(f"depth count source must be one of {SOURCES}, got {source!r}")
    return (count_regions if source == "regions" else count_edges)(depth, plane, roi, cfg, rgb)
