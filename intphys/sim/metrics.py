"""Physical sanity measures of a simulated trajectory, for the simulate stage's metrics."""

from __future__ import annotations

import numpy as np

from intphys.sim.checks import in_boxes, in_open_box_interior
from intphys.sim.solver import FLUID, GRANULAR, RIGID


def rigidity_error(positions: np.ndarray, instance: np.ndarray, body: int) -> float:
    """Largest change of a body's pairwise particle distances over the trajectory,
    relative to the body's size (0 for an exactly rigid body)."""
    x = positions[:, instance == body].astype(np.float64)
    d = np.linalg.norm(x[:, :, None] - x[:, None], axis=-1)
    size = d[0].max()
    return float(np.abs(d - d[0]).max() / size)


def trajectory_metrics(traj: dict, wall: float) -> dict[str, float]:
    pos = traj["particles/position"]
    mat = traj["particles/material"]
    inst = traj["particles/instance"]
    poses, boxes = traj["shapes/pose"], traj["shapes/boxes"]
    attrs = traj["attrs"]
    r = attrs["particle_radius"]
    in_wall = max(int(in_boxes(pos[f], boxes, poses[f]).sum()) for f in range(len(pos)))
    out = {
        "particles": int(pos.shape[1]),
        "non_finite": int((~np.isfinite(pos)).sum()),
        "max_particles_in_walls": in_wall,
        "min_height_over_radius": float(pos[..., 2].min() / r),
    }
    if (mat == RIGID).any():
        out["max_rigidity_error"] = max(rigidity_error(pos, inst, b) for b in np.unique(inst[inst >= 0]))
    names = attrs["shape_names"]
    if "container" in names and (mat == FLUID).any():
        k = names.index("container")
        size = attrs["container_size_xyz"]
        inside = in_open_box_interior(pos[-1][mat == FLUID], size, wall, poses[-1][k])
        out["fluid_in_container_final"] = float(inside.mean())
    if (mat == GRANULAR).any():
        g = pos[:, mat == GRANULAR]
        out["granular_mean_displacement"] = float(np.linalg.norm(g[-1] - g[0], axis=-1).mean())
        out["granular_max_height"] = float(g[..., 2].max())  # grains are never launched above the pile
    return out
