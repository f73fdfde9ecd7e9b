"""Reading and writing ``data/sim/<Scene>.zarr`` (the simulate stage's data contract)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import zarr

from intphys.io.stores import open_store, write_array
from intphys.sim.run import Trajectory


def write_trajectory(root: zarr.Group, traj_id: int, traj: Trajectory, setting: str, split: str) -> None:
    """One trajectory group per the contract; frames are chunked in blocks of 16."""
    g = root.create_group(f"trajectories/{traj_id:06d}")
    g.attrs.update({"setting": setting, "split": split, **traj.attrs})
    f, n, _ = traj.positions.shape
    fc = min(f, 16)
    write_array(g, "particles/position", traj.positions.astype(np.float32), (fc, n, 3))
    write_array(g, "particles/material", traj.material.astype(np.int8))
    write_array(g, "particles/instance", traj.instance.astype(np.int16))
    m = traj.shape_points.shape[1]
    write_array(g, "shapes/position", traj.shape_points.astype(np.float32), (fc, m, 3))
    write_array(g, "shapes/shape_index", traj.shape_point_index.astype(np.int16))
    write_array(g, "shapes/pose", traj.shape_poses.astype(np.float32))
    write_array(g, "shapes/boxes", traj.boxes.astype(np.float32))
    write_array(g, "actions", traj.actions.astype(np.float32))


def open_sim(path: str | Path, scene: str | None = None) -> zarr.Group:
    """The sim store, refused unless complete."""
    return open_store(path, scene)


def read_trajectory(root: zarr.Group, traj_id: str | int) -> dict[str, np.ndarray | dict]:
    key = traj_id if isinstance(traj_id, str) else f"{traj_id:06d}"
    g = root[f"trajectories/{key}"]
    out: dict[str, np.ndarray | dict] = {
        name: g[name][...]
        for name in (
            "particles/position",
            "particles/material",
            "particles/instance",
            "shapes/position",
            "shapes/shape_index",
            "shapes/pose",
            "shapes/boxes",
            "actions",
        )
    }
    out["attrs"] = g.attrs.asdict()
    return out
