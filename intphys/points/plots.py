"""Previews of the extracted points: counts per object over time (a DVC plot) and a PNG
of extracted against true points, projected into one camera."""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path

import numpy as np

from intphys.labels import FLUID, GRANULAR, cube_label
from intphys.render.cameras import project
from intphys.render.run import PALETTE, _atomic_image

COUNT_COLUMNS = {"fluid": FLUID, "granular": GRANULAR, "cube0": cube_label(0), "cube1": cube_label(1),
                 "cube2": cube_label(2)}  # fmt: skip
"""The columns of every scene's counts CSV (an object a scene lacks counts 0), so one
plot definition fits all."""


def write_counts_csv(path: str | Path, frames: list[tuple[np.ndarray, np.ndarray]]) -> None:
    """frame, then the number of extracted points of each object in it."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["frame", *COUNT_COLUMNS])
    for f, (_, labels) in enumerate(frames):
        w.writerow([f, *(int((labels == lab).sum()) for lab in COUNT_COLUMNS.values())])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(buf.getvalue())
    os.replace(tmp, path)


def draw_points(points: np.ndarray, labels: np.ndarray, w2c: np.ndarray, K: np.ndarray, size: int,
                scale: int) -> np.ndarray:  # fmt: skip
    """An image (size * scale)^2 of ``points`` seen by one camera, far points first,
    each a disc of its label's colour on white."""
    import cv2

    img = np.full((size * scale, size * scale, 3), 255, np.uint8)
    if len(points) == 0:
        return img
    uv, z = project(points.astype(np.float64), w2c.astype(np.float64), K.astype(np.float64))
    for i in np.argsort(-z):
        if z[i] > 0:
            c = tuple(int(v) for v in PALETTE[labels[i]])
            cv2.circle(img, (int(uv[i, 0] * scale), int(uv[i, 1] * scale)), max(1, scale // 2), c, -1, cv2.LINE_AA)
    return img


def write_points_png(
    path: str | Path, frames: list[tuple[np.ndarray, np.ndarray]], truth: np.ndarray, true_labels: np.ndarray,
    w2c: np.ndarray, K: np.ndarray, size: int, n_frames: int, scale: int = 4,
) -> None:  # fmt: skip
    """Evenly spaced frames in columns: the true particles (top row) over the extracted
    points (bottom row), seen by camera ``w2c``, ``K``."""
    import imageio.v3 as iio

    idx = np.unique(np.linspace(0, len(frames) - 1, n_frames).round().astype(int))
    gap = np.full((size * scale, 4, 3), 160, np.uint8)
    top, bottom = [], []
    for f in idx:
        top += [draw_points(truth[f], true_labels, w2c, K, size, scale), gap]
        bottom += [draw_points(frames[f][0], frames[f][1], w2c, K, size, scale), gap]
    grid = np.concatenate([np.concatenate(top[:-1], 1), np.full((4, len(idx) * (size * scale + 4) - 4, 3), 160,
                           np.uint8), np.concatenate(bottom[:-1], 1)], 0)  # fmt: skip
    _atomic_image(Path(path), lambda t: iio.imwrite(t, grid))
