"""Reading and writing ``data/sim/<Scene>.zarr`` (the simulate stage's data contract)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import zarr

from intphys.io.stores import open_store, write_array
from intphys.sim.run import Trajectory

KEYS = (
    "particles/position",
    "particles/material",
    "particles/instance",
    "shapes/position",
    "shapes/shape_index",
    "shapes/pose",
    "shapes/boxes",
    "actions",
)
PER_FRAME_CHUNKED = ("particles/position", "shapes/position")


def write_trajectory(root: zarr.Group, traj_id: int, traj: Trajectory, setting: str, split: str) -> None:
    """One trajectory group per the contract; frames are chunked in blocks of 16."""
    g = root.create_group(f"trajectories/{traj_id:06d}")
    g.attrs.update({"setting": setting, "split": split, **traj.attrs})
    record = traj.as_record()
    fc = min(traj.positions.shape[0], 16)
    for key in KEYS:
        data = np.ascontiguousarray(record[key])
        chunks = (fc, *data.shape[1:]) if key in PER_FRAME_CHUNKED else None
        write_array(g, key, data, chunks)


def open_sim(path: str | Path, scene: str | None = None) -> zarr.Group:
    """The sim store, refused unless complete."""
    return open_store(path, scene)


def read_trajectory(root: zarr.Group, traj_id: str | int) -> dict[str, np.ndarray | dict]:
    key = traj_id if isinstance(traj_id, str) else f"{traj_id:06d}"
    g = root[f"trajectories/{key}"]
    out: dict[str, np.ndarray | dict] = {name: g[name][...] for name in KEYS}
    out["attrs"] = g.attrs.asdict()
    return out
