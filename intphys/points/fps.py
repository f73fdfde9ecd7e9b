"""Farthest point sampling: each new sample is the point farthest from those already
chosen (the paper's supplementary, "Sampling 3D points").

``farthest_points`` calls fpsample (a compiled, well-kept implementation of the same
greedy rule); ``farthest_points_naive`` is the O(N M) numpy loop it is tested against.
Both start from the point nearest the cloud's centroid, so the result does not depend on
the order the points come in (only on exact ties).
"""

from __future__ import annotations

import numpy as np


def _start(points: np.ndarray) -> int:
    return int(np.argmin(((points - points.mean(0)) ** 2).sum(1)))


def sample_count(n: int, ratio: float, minimum: int) -> int:
    """Points kept of ``n`` at ``ratio``: at least ``minimum`` (or all there are)."""
    return min(n, max(minimum, int(round(n * ratio))))


def farthest_points_naive(points: np.ndarray, m: int) -> np.ndarray:
    """Indices (m,) of ``m`` farthest points of ``points`` (N, 3), in the order chosen."""
    n = len(points)
    if m >= n:
        return np.arange(n)
    idx = np.empty(m, np.int64)
    idx[0] = _start(points)
    d = ((points - points[idx[0]]) ** 2).sum(1)
    for k in range(1, m):
        idx[k] = int(np.argmax(d))
        d = np.minimum(d, ((points - points[idx[k]]) ** 2).sum(1))
    return idx


def farthest_points(points: np.ndarray, m: int) -> np.ndarray:
    """``farthest_points_naive`` by fpsample."""
    import fpsample

    n = len(points)
    if m >= n:
        return np.arange(n)
    if m <= 0:
        return np.zeros(0, np.int64)
    pc = np.ascontiguousarray(points, dtype=np.float32)
    return np.asarray(fpsample.fps_sampling(pc, m, start_idx=_start(pc)), dtype=np.int64)
