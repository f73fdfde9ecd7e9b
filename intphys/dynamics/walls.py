"""Rollout points kept off the known shapes' walls (``dynamics.shape_walls``).

The shapes are boxes whose states are known at every frame (the sim store's
``shapes/boxes`` and ``shapes/pose``). A learned step may carry an object point through a
container's wall, and in an open-loop rollout nothing brings it back: a cube that left
FluidCubeShake's container drifts on outside it (README, the dynamics section). After
each rollout step, every object point that ends beside a wall (within the box's extent
along its two long axes) is kept on the side of the wall's mid-plane it started on, at
the wall's face.
A rigid object is moved as a whole, by the largest correction of its points, so it stays
rigid. Boxes are walls across their thinnest axis only: a point that meets a box end-on is
not stopped. The table (shape 0) is left to ``dynamics.domain_clamp``.
"""

from __future__ import annotations

import numpy as np
import torch

from intphys.labels import CUBE0


def _local(points: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """World points (P, 3) in the frame of the shape whose world-from-shape transform is ``pose``."""
    return (points - pose[:3, 3]) @ pose[:3, :3]  # the rotation's inverse is its transpose


def keep_off_walls(old: torch.Tensor, new: torch.Tensor, labels: np.ndarray, boxes: np.ndarray,
                   pose0: np.ndarray, pose1: np.ndarray) -> torch.Tensor:  # fmt: skip
    """``new`` (P, 3), the points stepped from ``old`` (P, 3), with each one that would
    cross a wall put back on its face. ``boxes`` (B, 7): shape index, centre xyz, half
    extents xyz in the shape's frame; ``pose0`` / ``pose1`` (S, 4, 4): each shape's
    world-from-shape transform at the two frames."""
    out = new.clone()
    dt, dev = new.dtype, new.device
    poses0, poses1 = torch.as_tensor(pose0, dtype=dt, device=dev), torch.as_tensor(pose1, dtype=dt, device=dev)
    old_local: dict[int, torch.Tensor] = {}  # the start points in each shape's frame: one per shape, not per wall
    for b in boxes[boxes[:, 0] > 0]:
        s, a = int(b[0]), int(np.argmin(b[4:7]))
        c, h = torch.as_tensor(b[1:4], dtype=dt, device=dev), torch.as_tensor(b[4:7], dtype=dt, device=dev)
        if s not in old_local:
            old_local[s] = _local(old, poses0[s])
        p1 = poses1[s]
        q0, q1 = old_local[s] - c, _local(out, p1) - c  # out moves as walls stop points
        side = torch.where(q0[:, a] >= 0, 1.0, -1.0).to(dt)
        long_axes = [k for k in range(3) if k != a]
        beside = (q1[:, long_axes].abs() <= h[long_axes]).all(1)
        hit = beside & (side * q1[:, a] < h[a])
        if hit.any():
            q = q1[hit]
            q[:, a] = side[hit] * h[a]
            out[hit] = (q + c) @ p1[:3, :3].T + p1[:3, 3]
    correction = out - new
    for lab in np.unique(labels[labels >= CUBE0]):
        rows = torch.as_tensor(labels == lab, device=dev)
        corr = correction[rows]
        norms = corr.norm(dim=1)
        if norms.max() > 0:
            out[rows] = new[rows] + corr[norms.argmax()]
    return out


def keep_off_walls_naive(old: np.ndarray, new: np.ndarray, labels: np.ndarray, boxes: np.ndarray,
                         pose0: np.ndarray, pose1: np.ndarray) -> np.ndarray:  # fmt: skip
    """``keep_off_walls``, one point and one wall at a time in float64 (the tests' reference)."""
    out = new.astype(np.float64).copy()
    for b in boxes:
        s = int(b[0])
        if s == 0:
            continue
        c, h = b[1:4].astype(np.float64), b[4:7].astype(np.float64)
        a = int(np.argmin(h))
        inv0, inv1 = np.linalg.inv(pose0[s].astype(np.float64)), np.linalg.inv(pose1[s].astype(np.float64))
        for i in range(len(out)):
            q0 = inv0[:3, :3] @ old[i] + inv0[:3, 3] - c
            q1 = inv1[:3, :3] @ out[i] + inv1[:3, 3] - c
            side = 1.0 if q0[a] >= 0 else -1.0
            if all(abs(q1[k]) <= h[k] for k in range(3) if k != a) and side * q1[a] < h[a]:
                q1[a] = side * h[a]
                out[i] = pose1[s][:3, :3] @ (q1 + c) + pose1[s][:3, 3]
    for lab in np.unique(labels[labels >= CUBE0]):
        rows = np.nonzero(labels == lab)[0]
        corr = out[rows] - new[rows]
        k = int(np.argmax(np.linalg.norm(corr, axis=1)))
        out[rows] = new[rows] + corr[k]
    return out
