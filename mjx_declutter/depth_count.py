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


@dataclasses.dataclass(frozen=True)
class DepthConfig:
    """How a depth image becomes a count. The defaults are stated at 240x320 and for this scene's objects (the
    smallest stands 5 cm, which the 45° camera sees as a 3.5 cm step)."""
    rise: float = 0.01  # metres nearer than the table plane for a pixel to be an object's (sensor noise, a
    #                     thin mat: well under any object's 3.5 cm)
    jump: float = 0.015  # metres of depth between neighbouring pixels that separate two surfaces
    min_area: float = 20.0  # px^2 at 240x320 (scaled with H*W): the smallest region or contour counted
    refit: bool = True  # fit the table plane to each image (table_seen): calibration errors, a jittered camera

    def validate(self) -> "DepthConfig":
        for name in ("rise", "jump", "min_area"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"depth {name} must be finite and >= 0, got {value}")
        return self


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


def _parts(d: np.ndarray, plane: np.ndarray, roi: np.ndarray, cfg: DepthConfig):
    """uint8 (H, W) masks of one image: the object pixels inside the ROI, and those of them at a step between two
    surfaces (the depth range over the object pixels of their 3x3 neighbourhood exceeds ``jump``; an object's
    outline against the table is no step, so a small object keeps its pixels)."""
    if cfg.refit:
        plane = table_seen(d, plane, roi)
    objects = ((plane - d) > cfg.rise) & roi
    k = np.ones((3, 3), np.uint8)
    far = cv2.dilate(np.where(objects, d, 0.0).astype(np.float32), k)  # depths are > 0 and < 1 km
    near = cv2.erode(np.where(objects, d, 1e3).astype(np.float32), k)
    steps = objects & ((far - near) > cfg.jump)
    return objects.astype(np.uint8), steps.astype(np.uint8)


def region_labels(depth, plane, roi, cfg: DepthConfig = DepthConfig()) -> list[np.ndarray]:
    """Per image, int32 (H, W) labels of the counted regions (0: none), 1..k in no particular order."""
    cfg.validate()
    batch, _ = _batch(depth)
    min_area = cfg.min_area * batch.shape[1] * batch.shape[2] / REF_AREA
    out = []
    for d in batch:
        objects, steps = _parts(d, plane, roi, cfg)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(objects & (1 - steps), connectivity=4)
        keep = np.zeros(n, np.int32)
        big = np.flatnonzero(stats[1:, cv2.CC_STAT_AREA] >= min_area) + 1
        keep[big] = np.arange(1, len(big) + 1)
        out.append(keep[labels])
    return out


def count_regions(depth, plane, roi, cfg: DepthConfig = DepthConfig()) -> np.ndarray:
    """Depth images (N, H, W) -> int32 region counts (N,); a (H, W) image gives a 0-d count."""
    counts = np.asarray([int(lab.max()) for lab in region_labels(depth, plane, roi, cfg)], np.int32)
    return counts[0] if np.ndim(depth) == 2 else counts


def edge_maps(depth, plane, roi, cfg: DepthConfig = DepthConfig()) -> np.ndarray:
    """float32 (N, H, W) 0/1 maps of depth steps and the objects' outlines on the table: what contours.py counts."""
    cfg.validate()
    batch, added = _batch(depth)
    k = np.ones((3, 3), np.uint8)
    maps = np.empty(batch.shape, np.float32)
    for i, d in enumerate(batch):
        objects, steps = _parts(d, plane, roi, cfg)
        maps[i] = steps | (cv2.dilate(objects, k) - objects)  # steps, and the ring just outside each object
    return maps[0] if added else maps


def count_edges(depth, plane, roi, cfg: DepthConfig = DepthConfig()) -> np.ndarray:
    """Depth images -> int32 counts of external contours of their edge maps inside the ROI (contours.py's rule)."""
    rule = contours.ContourConfig(threshold=0.5, min_area=cfg.min_area, mode="external")
    return contours.count_contours(edge_maps(depth, plane, roi, cfg), rule, roi)


def count(source: str, depth, plane, roi, cfg: DepthConfig = DepthConfig()) -> np.ndarray:
    """The count of ``source`` (one of SOURCES) for depth images (N, H, W)."""
    if source not in SOURCES:
        raise ValueError(f"depth count source must be one of {SOURCES}, got {source!r}")
    return (count_regions if source == "regions" else count_edges)(depth, plane, roi, cfg)
