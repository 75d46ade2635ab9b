"""Contour counts from HED edge maps (host side): threshold -> close -> thin -> cv2.findContours -> count.

This is the thesis's reward signal from mid-level vision (§6.2.2, §8.2): an occluded object adds no outline
of its own, so its edges merge with its occluder's; moving it into clear view splits the blob and the count
rises. NOT jittable: it runs on the host between compiled epochs, once per rendered batch, after
`hed_flax` (render.py -> hed_flax.py -> contours.py -> env.set_contours).
"""
from __future__ import annotations

import dataclasses

import cv2
import jax.numpy as jnp
import numpy as np

from mjx_declutter.camera import REF_AREA

MODES = {"external": cv2.RETR_EXTERNAL, "list": cv2.RETR_LIST, "ccomp": cv2.RETR_CCOMP,
         "tree": cv2.RETR_TREE}


@dataclasses.dataclass(frozen=True)
class ContourConfig:
    """How an HED probability map becomes a contour count.

    threshold: a pixel is an edge when its fused HED probability is >= threshold. The default, 0.5, is the
      decision boundary of HED's sigmoid, and it is where the count works best on rendered tables. The
      BSDS500 weights were trained with HED's class-balanced loss, which weights the rare edge pixels by
      the share of non-edge pixels (about 0.9), so the map is high and wide around every edge: 20-36% of
      the fixture pixels exceed 0.5. Below about 0.5 these halos merge objects a few pixels apart; above
      0.7 outlines break into fragments that each count. On 40 random rendered tables (1-9 objects) the
      external count equals the number of separated object groups in 82% of scenes at 240x320 and 85% at
      480x640 for 0.5 (mean error 0.20 and 0.15 contours); 0.6 does as well at 240x320 but worse at
      480x640, 0.3 and 0.8 are worse at both (docs/hed.md, "Threshold").
    """

    threshold: float = 0.5  # edge if HED probability >= threshold (see the class docstring)
    close: int = 0  # side of the elliptical kernel of a morphological close before counting; 0 = off
    thin: bool = False  # Zhang-Suen thinning of the edge mask to 1-pixel lines before counting
    mode: str = "external"  # cv2.findContours retrieval: external, list, ccomp or tree
    min_area: float = 20.0  # a contour counts when its area (px^2 at 240x320, scaled with H*W) >= this

    def validate(self) -> None:
        if not 0.0 < self.threshold < 1.0:
            raise ValueError(f"contour threshold must lie in (0, 1), got {self.threshold}")
        if self.close < 0:
            raise ValueError(f"contour close kernel must be >= 0 pixels, got {self.close}")
        if self.mode not in MODES:
            raise ValueError(f"contour mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.min_area < 0:
            raise ValueError(f"contour min_area must be >= 0, got {self.min_area}")


def _as_batch(prob) -> tuple[np.ndarray, bool]:
    prob = np.asarray(prob)
    if prob.ndim not in (2, 3) or 0 in prob.shape:
        raise ValueError(f"edge maps must have shape (N, H, W) or (H, W), got {prob.shape}")
    if not jnp.issubdtype(prob.dtype, jnp.floating):  # jnp's test also knows bfloat16
        raise ValueError(f"edge maps must be float probabilities in [0, 1], got dtype {prob.dtype}")
    prob = prob.astype(np.float32, copy=False)
    return (prob[None], True) if prob.ndim == 2 else (prob, False)


def thin(mask: np.ndarray) -> np.ndarray:
    """Zhang-Suen thinning (Comm. ACM 27(3), 1984) of a 0/1 mask to 8-connected 1-pixel lines.

    Vectorised: each sub-iteration tests every pixel at once from shifted views of the padded mask.
    """
    img = np.pad(mask.astype(bool), 1).astype(np.uint8)
    while True:
        changed = False
        for first in (True, False):
            c = img[1:-1, 1:-1]
            # Neighbours P2..P9, clockwise from north.
            p = [img[:-2, 1:-1], img[:-2, 2:], img[1:-1, 2:], img[2:, 2:],
                 img[2:, 1:-1], img[2:, :-2], img[1:-1, :-2], img[:-2, :-2]]
            b = sum(q.astype(np.int32) for q in p)
            a = sum(((p[i] == 0) & (p[(i + 1) % 8] == 1)).astype(np.int32) for i in range(8))
            p2, p4, p6, p8 = p[0], p[2], p[4], p[6]
            if first:
                side = ((p2 & p4 & p6) == 0) & ((p4 & p6 & p8) == 0)
            else:
                side = ((p2 & p4 & p8) == 0) & ((p2 & p6 & p8) == 0)
            drop = (c == 1) & (b >= 2) & (b <= 6) & (a == 1) & side
            if drop.any():
                c[drop] = 0
                changed = True
        if not changed:
            return img[1:-1, 1:-1]


def edge_masks(prob, cfg: ContourConfig = ContourConfig(), roi=None) -> np.ndarray:
    """Edge maps (N, H, W) or (H, W) -> uint8 masks (0/255) after threshold, close and thinning.

    roi: optional bool (H, W) region of interest (render.BatchRenderer.table_roi); edges outside it are dropped
    before the contours are traced.
    """
    cfg.validate()
    batch, added = _as_batch(prob)
    if roi is not None:
        roi = np.asarray(roi, bool)
        if roi.shape != batch.shape[1:]:
            raise ValueError(f"roi shape {roi.shape} does not match the edge maps' {batch.shape[1:]}")
        batch = np.where(roi, batch, 0.0)
    kernel = (cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (cfg.close, cfg.close)) if cfg.close else None)
    masks = np.empty(batch.shape, np.uint8)
    for i, p in enumerate(batch):
        m = (p >= cfg.threshold).astype(np.uint8)
        if kernel is not None:
            # BORDER_CONSTANT 0: no edge is invented at the image border.
            m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0)
        if cfg.thin:
            m = thin(m)
        masks[i] = m * 255
    return masks[0] if added else masks


def find_contours(prob, cfg: ContourConfig = ContourConfig(), roi=None) -> list[list[np.ndarray]]:
    """Edge maps (N, H, W) or (H, W) -> per image, the contours (cv2 point arrays) with area >= min_area.

    A (H, W) map returns the one image's list directly.
    """
    masks = edge_masks(prob, cfg, roi)
    added = masks.ndim == 2
    masks = masks[None] if added else masks
    min_area = cfg.min_area * masks.shape[1] * masks.shape[2] / REF_AREA
    out = []
    for m in masks:
        contours, _ = cv2.findContours(m, MODES[cfg.mode], cv2.CHAIN_APPROX_SIMPLE)
        out.append([c for c in contours if cv2.contourArea(c) >= min_area])
    return out[0] if added else out


def count_contours(prob, cfg: ContourConfig = ContourConfig(), roi=None) -> np.ndarray:
    """Edge maps (N, H, W) -> int32 counts (N,); a (H, W) map gives a 0-d count. roi: see edge_masks."""
    found = find_contours(prob, cfg, roi)
    if np.ndim(prob) == 2:
        return np.asarray(len(found), np.int32)
    return np.asarray([len(c) for c in found], np.int32)


def draw_overlay(images, contours, color=(255, 0, 0), thickness: int = 1) -> np.ndarray:
    """Draws `find_contours` output over images for plots; returns uint8 RGB (N, H, W, 3) or (H, W, 3).

    images: uint8 RGB (N, H, W, 3), or edge maps (N, H, W) in [0, 1] drawn as grey; a single image with a
    single contour list also works.
    """
    arr = np.asarray(images)
    single = arr.ndim == 2 or (arr.ndim == 3 and arr.shape[-1] == 3 and arr.dtype == np.uint8)
    if single:
        arr, contours = arr[None], [contours]
    if arr.ndim == 3:  # edge maps -> grey RGB
        arr = np.repeat((np.clip(arr, 0.0, 1.0) * 255).round().astype(np.uint8)[..., None], 3, axis=-1)
    if arr.ndim != 4 or arr.shape[-1] != 3 or arr.dtype != np.uint8:
        raise ValueError(f"overlay images must be uint8 RGB (N, H, W, 3) or edge maps (N, H, W), "
                         f"got {arr.dtype}{arr.shape}")
    if len(contours) != len(arr):
        raise ValueError(f"got {len(contours)} contour lists for {len(arr)} images")
    out = arr.copy()
    for img, cs in zip(out, contours):
        cv2.drawContours(img, cs, -1, tuple(int(c) for c in color), thickness)
    return out[0] if single else out
