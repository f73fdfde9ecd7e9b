"""``data/points/<Scene>.zarr``: the extracted point clouds of every frame (data contract).

- ``trajectories/<id>/points`` float32 (P, 3), ``trajectories/<id>/labels`` uint8 (P,),
  ``trajectories/<id>/offsets`` int64 (F + 1,): frame f holds rows offsets[f]:offsets[f+1];
  the group's attrs carry the trajectory's ``setting`` and ``split``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import zarr

from intphys.io.stores import open_store, write_array

KEYS = ("points", "labels", "offsets")


def pack_frames(frames: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """[(points (P_f, 3), labels (P_f,))] per frame -> points (P, 3), labels (P,), offsets (F + 1,)."""
    offsets = np.zeros(len(frames) + 1, np.int64)
    offsets[1:] = np.cumsum([len(p) for p, _ in frames])
    if not frames:
        return np.zeros((0, 3), np.float32), np.zeros(0, np.uint8), offsets
    points = np.concatenate([p for p, _ in frames]).astype(np.float32).reshape(-1, 3)
    labels = np.concatenate([lab for _, lab in frames]).astype(np.uint8)
    return points, labels, offsets


def unpack_frames(points: np.ndarray, labels: np.ndarray, offsets: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Inverse of ``pack_frames``."""
    return [(points[a:b], labels[a:b]) for a, b in zip(offsets[:-1], offsets[1:], strict=True)]


def write_points_trajectory(
    root: zarr.Group, traj_id: str, attrs: dict, frames: list[tuple[np.ndarray, np.ndarray]]
) -> None:  # fmt: skip
    g = root.create_group(f"trajectories/{traj_id}")
    g.attrs.update(attrs)
    points, labels, offsets = pack_frames(frames)
    write_array(g, "points", points, chunks=(max(1, min(len(points), 1 << 16)), 3))
    write_array(g, "labels", labels, chunks=(max(1, min(len(labels), 1 << 16)),))
    write_array(g, "offsets", offsets, chunks=(len(offsets),))


def open_points(path: str | Path, scene: str | None = None) -> zarr.Group:
    """The points store, refused unless complete."""
    return open_store(path, scene)


def read_points(root: zarr.Group, traj_id: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """(points (P_f, 3), labels (P_f,)) of every frame of one trajectory."""
    g = root[f"trajectories/{traj_id}"]
    return unpack_frames(g["points"][...], g["labels"][...], g["offsets"][...])
