"""Pinhole cameras in the data contract's convention (OpenGL, as FleX's view matrices).

``world_to_camera`` (4, 4) maps world points into a camera frame that looks along -z
with y up. A world point p projects as q = world_to_camera @ [p, 1];
(x, y, z) = (q_x, -q_y, -q_z); column = fx * x / z + cx, row = fy * y / z + cy, with
row 0 at the top of the image. ``project`` and ``unproject`` are inverses.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from intphys.config import CameraRigParams

Z_UP = (0.0, 0.0, 1.0)


def look_at(eye: np.ndarray, target: np.ndarray, up: tuple[float, float, float] | np.ndarray = Z_UP) -> np.ndarray:
    """world_to_camera (4, 4) of a camera at ``eye`` looking at ``target``; ``up`` is the
    world direction that appears upwards in the image."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    forward = target - eye
    if np.linalg.norm(forward) < 1e-12:
        raise ValueError(f"look_at: eye {eye.tolist()} and target {target.tolist()} coincide")
    back = -forward / np.linalg.norm(forward)  # the camera's +z points away from the view
    right = np.cross(up, back)
    if np.linalg.norm(right) < 1e-9:
        raise ValueError(f"look_at: up {up.tolist()} is parallel to the viewing direction")
    right /= np.linalg.norm(right)
    cam_up = np.cross(back, right)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, cam_up, back, eye
    return np.linalg.inv(c2w)


def intrinsics(fov_y_deg: float, width: int, height: int) -> np.ndarray:
    """K (3, 3) in pixels for a vertical field of view; square pixels, centred principal point."""
    if not 0 < fov_y_deg < 180:
        raise ValueError(f"fov_y_deg: expected a number in (0, 180), got {fov_y_deg}")
    fy = 0.5 * height / math.tan(math.radians(fov_y_deg) / 2)
    return np.array([[fy, 0.0, 0.5 * width], [0.0, fy, 0.5 * height], [0.0, 0.0, 1.0]])


def project(points: np.ndarray, world_to_camera: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) -> pixel coordinates (N, 2) as (column, row), and depth (N,)
    along the viewing direction (positive in front of the camera)."""
    points = np.asarray(points, np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points: expected shape (N, 3), got {points.shape}")
    q = points @ world_to_camera[:3, :3].T + world_to_camera[:3, 3]
    x, y, z = q[:, 0], -q[:, 1], -q[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        col = K[0, 0] * x / z + K[0, 2]
        row = K[1, 1] * y / z + K[1, 2]
    return np.stack([col, row], -1), z


def unproject(pixels: np.ndarray, depth: np.ndarray, world_to_camera: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Inverse of ``project``: pixel coordinates (N, 2) and depths (N,) -> world points (N, 3)."""
    pixels, depth = np.asarray(pixels, np.float64), np.asarray(depth, np.float64)
    x = (pixels[:, 0] - K[0, 2]) / K[0, 0] * depth
    y = (pixels[:, 1] - K[1, 2]) / K[1, 1] * depth
    q = np.stack([x, -y, -depth], -1)
    c2w = np.linalg.inv(world_to_camera)
    return q @ c2w[:3, :3].T + c2w[:3, 3]


def ring_of_cameras(
    n: int, radius: float, heights: tuple[float, ...], target: np.ndarray, azimuth_offset_deg: float = 0.0
) -> np.ndarray:
    """world_to_camera (n, 4, 4) of ``n`` cameras evenly around the z axis through
    ``target``, at ``radius`` from it horizontally, looking at it; camera k stands at
    ``heights[k % len(heights)]`` above the table (mixed elevations: less occlusion)."""
    target = np.asarray(target, float)
    out = []
    for k in range(n):
        a = math.radians(azimuth_offset_deg) + 2 * math.pi * k / n
        eye = target + [radius * math.cos(a), radius * math.sin(a), 0.0]
        eye[2] = heights[k % len(heights)]
        out.append(look_at(eye, target))
    return np.stack(out)


def camera_rig(rig: CameraRigParams, views: int, size: int) -> tuple[np.ndarray, np.ndarray]:
    """(world_to_camera (V, 4, 4), intrinsics (V, 3, 3)) of a ``CameraRigParams`` at a
    square image ``size``, both float32 as the render store holds them."""
    w2c = ring_of_cameras(views, rig.radius, rig.heights, rig.target, rig.azimuth_offset_deg)
    K = np.stack([intrinsics(rig.fov_y_deg, size, size)] * views)
    return w2c.astype(np.float32), K.astype(np.float32)
