"""Reading ``data/sim/<Scene>.zarr``: what the later stages need, without Taichi."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import zarr

from intphys.io.stores import open_store

# particles/material codes of the contract
MATERIAL_FLUID, MATERIAL_RIGID, MATERIAL_GRANULAR = 0, 1, 2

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


def open_sim(path: str | Path, scene: str | None = None) -> zarr.Group:
    """The sim store, refused unless complete."""
    return open_store(path, scene)


def trajectory_ids(root: zarr.Group) -> list[str]:
    """Six-digit trajectory ids in store order."""
    return sorted(root["trajectories"].group_keys())


def read_trajectory(root: zarr.Group, traj_id: str | int) -> dict[str, np.ndarray | dict]:
    """Every array of one trajectory under the store's keys, plus ``attrs`` (setting,
    split and the simulator's attributes)."""
    key = traj_id if isinstance(traj_id, str) else f"{traj_id:06d}"
    g = root[f"trajectories/{key}"]
    out: dict[str, np.ndarray | dict] = {name: g[name][...] for name in KEYS}
    out["attrs"] = g.attrs.asdict()
    return out
