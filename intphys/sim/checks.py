"""Geometric checks on simulated output, shared by the simulate stage's metrics and tests."""

from __future__ import annotations

import numpy as np


def local_coords(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """World points (N, 3) in the frame of a (4, 4) world-from-shape pose."""
    return (points - pose[:3, 3]) @ pose[:3, :3]


def in_boxes(points: np.ndarray, boxes: np.ndarray, poses: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Which points (N, 3) lie inside any box (B, 7) shrunk by ``margin``; ``poses`` (S, 4, 4)."""
    inside = np.zeros(len(points), bool)
    for row in boxes:
        loc = local_coords(points, poses[int(row[0])]) - row[1:4]
        inside |= np.all(np.abs(loc) < row[4:7] - margin, axis=1)
    return inside


def in_open_box_interior(
    points: np.ndarray, size: tuple[float, float, float], wall: float, pose: np.ndarray, above: float = 0.0
) -> np.ndarray:
    """Points within an open box's inner volume (walls excluded), extended ``above`` its rim."""
    loc = local_coords(points, pose)
    x, y, z = size
    return (
        (np.abs(loc[:, 0]) < 0.5 * x - wall)
        & (np.abs(loc[:, 1]) < 0.5 * y - wall)
        & (loc[:, 2] > wall)
        & (loc[:, 2] < z + above)
    )
