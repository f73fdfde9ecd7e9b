"""Chamfer distance and the spacing loss (the paper's eqs. for L_c and L_s), in torch for
training and with a KD-tree for evaluation against the simulator's many particles; each
beside a naive reference."""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree


def chamfer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """L_c(a, b): mean squared distance from each point of a (n, 3) to its nearest in
    b (m, 3), plus the same from b to a. Both sets must be non-empty."""
    if len(a) == 0 or len(b) == 0:
        raise ValueError(f"chamfer: empty point set (a {tuple(a.shape)}, b {tuple(b.shape)})")
    d2 = torch.cdist(a, b).square()
    return d2.min(1).values.mean() + d2.min(0).values.mean()


def chamfer_naive(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    ab = torch.stack([min(((x - y) ** 2).sum() for y in b) for x in a]).mean()
    ba = torch.stack([min(((y - x) ** 2).sum() for x in a) for y in b]).mean()
    return ab + ba


def centroid_gap(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """|mean(a) - mean(b)|^2 of two point sets (n, 3) and (m, 3): a set-level term that
    needs no correspondence, with a gradient that moves every point of a alike. Both sets
    must be non-empty."""
    if len(a) == 0 or len(b) == 0:
        raise ValueError(f"centroid_gap: empty point set (a {tuple(a.shape)}, b {tuple(b.shape)})")
    return (a.mean(0) - b.mean(0)).square().sum()


def nearest_gap(x: torch.Tensor) -> torch.Tensor:
    """(n,) distance of each point to its nearest other point (inf when alone)."""
    d = torch.cdist(x, x)
    return (d + torch.diag(torch.full((len(x),), float("inf"), dtype=x.dtype, device=x.device))).min(1).values


def spacing_loss(x: torch.Tensor, d_min: float) -> torch.Tensor:
    """L_s: sum over points of ReLU(d_min - distance to the nearest other point)^2.
    (The paper writes the squared distance inside the ReLU; with its d_min = 0.08 that
    would push apart points 0.28 apart, beyond its neighbour radius, so we gate the
    distance itself.)"""
    if len(x) < 2:
        return x.sum() * 0.0
    return torch.relu(d_min - nearest_gap(x)).square().sum()


def spacing_loss_naive(x: torch.Tensor, d_min: float) -> torch.Tensor:
    total = x.sum() * 0.0
    for i in range(len(x)):
        others = [((x[i] - x[j]) ** 2).sum().sqrt() for j in range(len(x)) if j != i]
        if others:
            total = total + torch.relu(d_min - torch.stack(others).min()) ** 2
    return total


def chamfer_np(a: np.ndarray, b: np.ndarray) -> float:
    """L_c with KD-trees, for large sets (evaluation); NaN when either set is empty."""
    if len(a) == 0 or len(b) == 0:
        return float("nan")
    da, _ = cKDTree(b).query(a)
    db, _ = cKDTree(a).query(b)
    return float(np.mean(da**2) + np.mean(db**2))
