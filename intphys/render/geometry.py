"""Meshes for what the renderer draws, computed from one simulated frame.

Water is drawn as a smooth surface: particles are splatted onto a grid, smoothed with a
Gaussian, and the iso-surface is extracted by marching cubes (scikit-image). Each cube's
pose is the least-squares rigid fit (Kabsch) of its rest lattice to its particles, so a
rendered cube is an exact box however its particles jitter.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from skimage import measure


def fluid_density_grid(
    positions: np.ndarray, spacing: float, cell_spacings: float, smoothing_spacings: float
) -> tuple[np.ndarray, np.ndarray, float]:
    """Particles (N, 3) -> (density (X, Y, Z), origin (3,), cell size).

    The density is 1 where particles sit at their rest spacing, 0 far from them; the
    grid pads the particles' bounding box so the iso-surface closes."""
    cell = cell_spacings * spacing
    sigma = smoothing_spacings * spacing / cell
    pad = int(np.ceil(3 * sigma)) + 2
    lo = positions.min(0) - pad * cell
    dims = np.ceil((positions.max(0) + pad * cell - lo) / cell).astype(int) + 1
    # Cloud-in-cell: each particle is shared among its 8 surrounding grid nodes by
    # trilinear weights, so the field does not snap to the grid.
    u = (positions - lo) / cell
    base = np.floor(u).astype(int)
    frac = u - base
    counts = np.zeros(dims, np.float64)
    for corner in np.ndindex(2, 2, 2):
        c = np.array(corner)
        w = np.prod(np.where(c, frac, 1.0 - frac), axis=1)
        np.add.at(counts, tuple((base + c).T), w)
    # one particle per spacing^3 is rest density: (cell / spacing)^3 particles per cell
    density = ndimage.gaussian_filter(counts, sigma, mode="constant") * (spacing / cell) ** 3
    density = density.astype(np.float32)
    return density, lo, cell


def fluid_surface(
    positions: np.ndarray, spacing: float, cell_spacings: float, smoothing_spacings: float, level: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The water surface: vertices (V, 3), faces (T, 3), outward vertex normals (V, 3)."""
    if len(positions) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), int), np.zeros((0, 3))
    density, lo, cell = fluid_density_grid(positions, spacing, cell_spacings, smoothing_spacings)
    if density.max() <= level:  # too few particles to reach the level anywhere
        return np.zeros((0, 3)), np.zeros((0, 3), int), np.zeros((0, 3))
    verts, faces, normals, _ = measure.marching_cubes(density, level=level, spacing=(cell, cell, cell))
    # marching_cubes winds faces clockwise seen from outside (its normals point out, down
    # the gradient); OpenGL culls clockwise faces, so reverse them.
    return verts + lo, np.ascontiguousarray(faces[:, ::-1]), normals


def rigid_fit(template: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The rigid motion (4, 4) that best maps ``template`` (N, 3) onto ``points`` (N, 3)
    in least squares (Kabsch, with the reflection removed)."""
    ct, cp = template.mean(0), points.mean(0)
    h = (template - ct).T @ (points - cp)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    rot = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rot, cp - rot @ ct
    return out


def cube_template(particles_per_cube: int, spacing: float) -> tuple[np.ndarray, float]:
    """The rest lattice of a simulated cube (in the simulator's particle order, centred)
    and the cube's half extent (its particles' outer faces)."""
    n = round(particles_per_cube ** (1 / 3))
    if n**3 != particles_per_cube:
        raise ValueError(f"cube_particles: {particles_per_cube} is not a cube number")
    g = (np.arange(n) - (n - 1) / 2) * spacing
    return np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3), 0.5 * n * spacing


def cube_poses(positions: np.ndarray, instance: np.ndarray, template: np.ndarray) -> np.ndarray:
    """World-from-cube poses (K, 4, 4) of the K rigid bodies in one frame."""
    k = int(instance.max()) + 1 if (instance >= 0).any() else 0
    return np.stack([rigid_fit(template, positions[instance == i]) for i in range(k)]) if k else np.zeros((0, 4, 4))
