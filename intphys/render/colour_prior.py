"""Instance masks from colour alone (the paper's colour prior), and their IoU.

``colour_mask`` is what the pipeline uses: OpenCV's HSV conversion and ``inRange``.
``colour_mask_naive`` is the same rule written out in numpy, as the reference the test
compares it with.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from intphys import labels as L
from intphys.config import ColourPriorParams, HsvRange

# The labels each scene can hold; the prior looks for these colours only.
SCENE_LABELS = {
    "FluidPour": (L.FLUID, L.SHAPE),
    "FluidCubeShake": (L.FLUID, L.SHAPE, "cubes"),
    "GranularPush": (L.GRANULAR, L.SHAPE),
}


def prior_ranges(cp: ColourPriorParams, scene: str) -> list[tuple[int, HsvRange]]:
    """(label, range) pairs of a scene, in the order they are applied."""
    out: list[tuple[int, HsvRange]] = []
    by_label = {L.FLUID: cp.fluid, L.GRANULAR: cp.granular, L.SHAPE: cp.shapes}
    for item in SCENE_LABELS[scene]:
        if item == "cubes":
            out += [(L.cube_label(k), r) for k, r in enumerate(cp.cubes)]
        else:
            out.append((item, by_label[item]))
    return out


def _hue_spans(r: HsvRange) -> list[tuple[int, int]]:
    lo, hi = r.hue
    return [(lo, hi)] if lo <= hi else [(lo, 179), (0, hi)]


def colour_mask(rgb: np.ndarray, ranges: Iterable[tuple[int, HsvRange]]) -> np.ndarray:
    """rgb (..., H, W, 3) uint8 -> labels (..., H, W) uint8; a later range overrides an
    earlier one where they overlap (the shipped ranges do not)."""
    import cv2

    rgb = np.ascontiguousarray(rgb, np.uint8)
    flat = rgb.reshape(-1, *rgb.shape[-3:])
    out = np.zeros(flat.shape[:-1], np.uint8)
    for i, img in enumerate(flat):
        hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)
        for label, r in ranges:
            hit = np.zeros(img.shape[:2], np.uint8)
            for h0, h1 in _hue_spans(r):
                lo = np.array([h0, r.saturation[0], r.value[0]], np.uint8)
                hi = np.array([h1, r.saturation[1], r.value[1]], np.uint8)
                hit |= cv2.inRange(hsv, lo, hi)
            out[i][hit > 0] = label
    return out.reshape(rgb.shape[:-1])


def rgb_to_hsv_naive(rgb: np.ndarray) -> np.ndarray:
    """OpenCV's 8-bit RGB -> HSV: H = hue in degrees / 2, S = 255 (max - min) / max, V = max."""
    c = rgb.astype(np.float64)
    r, g, b = c[..., 0], c[..., 1], c[..., 2]
    v = c.max(-1)
    d = v - c.min(-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(v > 0, 255.0 * d / v, 0.0)
        h_gb = np.where(v == g, 120.0 + 60.0 * (b - r) / d, 240.0 + 60.0 * (r - g) / d)
        h = np.where(v == r, 60.0 * (g - b) / d, h_gb)
    h = np.where(d > 0, h, 0.0)
    h = np.where(h < 0, h + 360.0, h)
    hsv = np.stack([np.round(h / 2.0) % 180, np.round(s), v], -1)
    return hsv.astype(np.uint8)


def colour_mask_naive(rgb: np.ndarray, ranges: Iterable[tuple[int, HsvRange]]) -> np.ndarray:
    hsv = rgb_to_hsv_naive(rgb).astype(int)
    out = np.zeros(rgb.shape[:-1], np.uint8)
    for label, r in ranges:
        in_hue = np.zeros(rgb.shape[:-1], bool)
        for h0, h1 in _hue_spans(r):
            in_hue |= (hsv[..., 0] >= h0) & (hsv[..., 0] <= h1)
        s_ok = (hsv[..., 1] >= r.saturation[0]) & (hsv[..., 1] <= r.saturation[1])
        v_ok = (hsv[..., 2] >= r.value[0]) & (hsv[..., 2] <= r.value[1])
        out[in_hue & s_ok & v_ok] = label
    return out


def iou_counts(mask: np.ndarray, truth: np.ndarray, labels: Iterable[int]) -> dict[int, tuple[int, int]]:
    """Per label: (intersection, union) pixel counts of ``mask`` against ``truth``."""
    out = {}
    for lab in labels:
        a, b = mask == lab, truth == lab
        out[lab] = (int((a & b).sum()), int((a | b).sum()))
    return out
