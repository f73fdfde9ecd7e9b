"""Writing ``data/sim/<Scene>.zarr`` (the simulate stage's data contract); the readers
live in ``intphys.io.sim`` so later stages need not import Taichi."""

from __future__ import annotations

import numpy as np
import zarr

from intphys.io.sim import KEYS, open_sim, read_trajectory
from intphys.io.stores import write_array
from intphys.sim.run import Trajectory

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


__all__ = ["KEYS", "PER_FRAME_CHUNKED", "open_sim", "read_trajectory", "write_trajectory"]
