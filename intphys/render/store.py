"""Reading and writing ``data/render/<Scene>.zarr`` (the render stage's data contract).

Images are chunked one frame of one view and sharded one video (all frames of one
view) per file, so a reader can pull single images and a trajectory is a few files.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import zarr

from intphys.io.stores import StoreError, open_store, write_array

IMAGE_KEYS = ("rgb", "mask", "segmentation")


def write_cameras(root: zarr.Group, world_to_camera: np.ndarray, intrinsics: np.ndarray) -> None:
    write_array(root, "cameras/world_to_camera", np.asarray(world_to_camera, np.float32))
    write_array(root, "cameras/intrinsics", np.asarray(intrinsics, np.float32))


def write_render_trajectory(root: zarr.Group, traj_id: str, attrs: dict, images: dict[str, np.ndarray]) -> None:
    """One trajectory: rgb (F, V, H, W, 3), mask and segmentation (F, V, H, W), uint8."""
    g = root.create_group(f"trajectories/{traj_id}")
    g.attrs.update(attrs)
    for key in IMAGE_KEYS:
        data = np.ascontiguousarray(images[key], np.uint8)
        f, v = data.shape[:2]
        write_array(g, key, data, chunks=(1, 1, *data.shape[2:]), shards=(f, 1, *data.shape[2:]))


def open_render(path: str | Path, scene: str | None = None) -> zarr.Group:
    """The render store, refused unless complete and holding its cameras."""
    root = open_store(path, scene)
    for key in ("cameras/world_to_camera", "cameras/intrinsics"):
        if key not in root:
            raise StoreError(f"{path}: no {key}; not a render store")
    return root


def read_cameras(root: zarr.Group) -> tuple[np.ndarray, np.ndarray]:
    """(world_to_camera (V, 4, 4), intrinsics (V, 3, 3))."""
    return root["cameras/world_to_camera"][...], root["cameras/intrinsics"][...]
