"""Labelled point clouds from the trained radiance field (the paper's "Explicit 3D
representation from pixelNeRF" and supplementary "Sampling 3D points").

For one frame: the field is conditioned on the frame's input views; its density is
queried at the centres of a regular grid over the scene's region; a cell is kept when
its occupancy 1 - exp(-sigma * delta) (delta: the cube root of the cell volume) exceeds
the threshold; each kept cell takes the label the field's label head gives it (with
``cube_labels: masks``, a cube cell's instance then comes from a vote of the input views'
masks); actuated and static shapes and the background are dropped; each object is
subsampled by farthest point sampling.

A dense query is most of the cost, and most of the grid is empty, so two cheap tests
come first:
- the visual hull of the masks: a cell whose centre projects onto background in any
  input view that sees it is dropped (every object, visible or hidden behind another,
  is inside the union of the non-background masks of every view);
- a coarse pass: the field is queried at the centres of the blocks of
  ``coarse_factor``^3 cells that hold a hull cell, and only the cells of blocks that
  are, or touch, one denser than ``coarse_occupancy`` (at the fine cell size) are
  queried in full. A thin object between block centres could be missed; the benchmark
  counts the occupied cells the coarse pass loses against a full query.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy import ndimage
from torch import nn

from intphys.labels import BACKGROUND, CUBE0, SHAPE
from intphys.perception.model import class_to_label, project_points
from intphys.points.fps import farthest_points, sample_count


@dataclass(frozen=True)
class Grid:
    """A regular grid of ``shape`` cells over ``region`` (xmin, xmax, ymin, ymax, zmin, zmax)."""

    region: tuple[float, ...]
    shape: tuple[int, int, int]

    @property
    def step(self) -> np.ndarray:
        lo, hi = np.asarray(self.region[0::2]), np.asarray(self.region[1::2])
        return (hi - lo) / np.asarray(self.shape)

    @property
    def delta(self) -> float:
        """The length an occupancy is measured over: the cube root of a cell's volume."""
        return float(np.prod(self.step) ** (1.0 / 3.0))

    def centres(self, index: np.ndarray | None = None) -> np.ndarray:
        """Centres (N, 3) of the cells at integer ``index`` (N, 3); all cells (in C order) when None."""
        if index is None:
            index = np.stack(np.unravel_index(np.arange(np.prod(self.shape)), self.shape), -1)
        return (np.asarray(self.region[0::2]) + (index + 0.5) * self.step).astype(np.float32)


def occupancy(sigma: torch.Tensor, delta: float) -> torch.Tensor:
    """1 - exp(-sigma delta): the opacity of a cell of size delta (NeRF's alpha)."""
    return 1.0 - torch.exp(-sigma * delta)


def in_visual_hull(
    points: np.ndarray, w2c: np.ndarray, K: np.ndarray, masks: np.ndarray
) -> np.ndarray:  # fmt: skip
    """(N,) bool: ``points`` (N, 3) project onto a non-background pixel of ``masks`` (V,
    H, W) in every view (cameras (V, 4, 4), (V, 3, 3)) that sees them, and at least one
    view sees them. The foreground is dilated by one pixel first: a mask pixel holds the
    label of the surface at its centre, so a point just inside an object's edge may
    project onto a background pixel beside it."""
    fg = ndimage.binary_dilation(masks != BACKGROUND, np.ones((1, 3, 3), bool))
    seen, hit = pixels_under(points, w2c, K, fg)
    return seen.any(0) & ~(seen & ~hit).any(0)


def pixels_under(
    points: np.ndarray, w2c: np.ndarray, K: np.ndarray, images: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(V, N) whether each view sees each of ``points`` (N, 3) (in front of it, inside the
    image), and the value of ``images`` (V, H, W) at the pixel it projects onto (0 where
    unseen)."""
    v, h, w = images.shape
    uv, z = project_points(torch.from_numpy(points)[None], torch.from_numpy(w2c), torch.from_numpy(K))
    uv, z = uv[0].numpy(), z[0].numpy()  # (V, N, 2), (V, N)
    col, row = np.floor(uv[..., 0]).astype(np.int64), np.floor(uv[..., 1]).astype(np.int64)
    seen = (z > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    values = np.zeros(seen.shape, images.dtype)
    for i in range(v):
        values[i, seen[i]] = images[i, row[i, seen[i]], col[i, seen[i]]]
    return seen, values


@torch.no_grad()
def query_field(
    model: nn.Module, feats: torch.Tensor, w2c: torch.Tensor, K: torch.Tensor, image_size: tuple[int, int],
    points: np.ndarray, chunk: int,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Density (N,) and contract label (N,) uint8 of the field at ``points`` (N, 3)."""
    sig, lab = [], []
    for s in range(0, len(points), chunk):
        x = torch.from_numpy(points[s : s + chunk])[None].to(feats.device)
        _, sigma, logits = model.query(feats, w2c, K, image_size, x)
        sig.append(sigma[0].cpu())
        lab.append(class_to_label(logits[0].argmax(-1)).to(torch.uint8).cpu())
    if not sig:
        return np.zeros(0, np.float32), np.zeros(0, np.uint8)
    return torch.cat(sig).numpy(), torch.cat(lab).numpy()


def dilate_cube_masks(masks: np.ndarray, pixels: int) -> np.ndarray:
    """``masks`` (V, H, W) with each cube label's region grown by ``pixels`` (3 x 3 steps,
    within each view) into the pixels no cube holds; a pixel two cubes grow into keeps
    its label."""
    if pixels <= 0:
        return masks
    cubes = np.unique(masks[masks >= CUBE0])
    step = np.ones((1, 3, 3), bool)
    grown = {lab: ndimage.binary_dilation(masks == lab, step, iterations=pixels) for lab in cubes}
    reach = sum(g.astype(np.int8) for g in grown.values())
    out = masks.copy()
    for lab, g in grown.items():
        out[g & (masks < CUBE0) & (reach == 1)] = lab
    return out


def vote_cube_labels(
    points: np.ndarray, labels: np.ndarray, w2c: np.ndarray, K: np.ndarray, masks: np.ndarray, dilation: int = 0
) -> np.ndarray:  # fmt: skip
    """``labels`` (N,) with each cube cell's (label >= CUBE0) replaced by the cube label
    that most input views' ``masks`` (V, H, W) show where its centre projects; views that
    show no cube there do not vote, ties go to the field's label, and a cell no view shows
    as a cube keeps it. The label head knows only the cubes of the training trajectories
    (Extrapolate adds a third); the colour prior tells every cube apart. With ``dilation``
    the cubes' masks grow by that many pixels first (``dilate_cube_masks``)."""
    cube = np.flatnonzero(labels >= CUBE0)
    if len(cube) == 0:
        return labels
    masks = dilate_cube_masks(masks, dilation)
    _, shown = pixels_under(points[cube], w2c, K, masks)
    shown = shown.astype(np.int64)
    n_cubes = int(max(shown.max(), labels[cube].max())) - CUBE0 + 1
    counts = np.zeros((len(cube), n_cubes))
    vi, ci = np.nonzero(shown >= CUBE0)
    np.add.at(counts, (ci, shown[vi, ci] - CUBE0), 1.0)
    counts[np.arange(len(cube)), labels[cube] - CUBE0] += 0.5  # ties (and no vote) keep the field's label
    out = labels.copy()
    out[cube] = (counts.argmax(1) + CUBE0).astype(labels.dtype)
    return out


@dataclass(frozen=True)
class ExtractSettings:
    grid: Grid
    threshold: float
    """Occupancy a kept cell exceeds (paper: 0.99)."""
    coarse_factor: int
    """Cells per coarse block along each axis; 1: no coarse pass."""
    coarse_occupancy: float
    """A block is refined when the occupancy (at the fine cell size) at its centre, or a
    neighbouring block's, exceeds this."""
    fps_ratio: float
    """Share of each object's occupied cells kept by farthest point sampling."""
    min_points: int
    """Each object keeps at least this many points (or all it has)."""
    chunk: int
    """Points per query of the field."""
    cube_votes: bool = False
    """Cube cells take their instance from the masks' vote (``vote_cube_labels``)."""
    cube_threshold: float | None = None
    """Occupancy a kept cube cell exceeds; None: ``threshold``."""
    cube_vote_dilation: int = 0
    """Pixels the cubes' masks grow by before the vote."""


def candidate_cells(
    model: nn.Module, feats: torch.Tensor, w2c_t: torch.Tensor, K_t: torch.Tensor, image_size: tuple[int, int],
    w2c: np.ndarray, K: np.ndarray, masks: np.ndarray, st: ExtractSettings
) -> np.ndarray:  # fmt: skip
    """Integer indices (N, 3) of the cells the dense query needs: in the visual hull and
    (with a coarse pass) in or beside a dense block."""
    g = st.grid
    hull = in_visual_hull(g.centres(), w2c, K, masks).reshape(g.shape)
    if st.coarse_factor <= 1:
        return np.argwhere(hull)
    f = st.coarse_factor
    padded = np.pad(hull, [(0, -n % f) for n in g.shape])
    cs = tuple(n // f for n in padded.shape)
    blocks = np.argwhere(padded.reshape(cs[0], f, cs[1], f, cs[2], f).any((1, 3, 5)))
    lo = blocks * f
    hi = np.minimum(lo + f, g.shape)
    centres = (np.asarray(g.region[0::2]) + (lo + hi) / 2.0 * g.step).astype(np.float32)
    sigma, _ = query_field(model, feats, w2c_t, K_t, image_size, centres, st.chunk)
    dense = np.zeros(cs, bool)
    dense[tuple(blocks.T)] = 1.0 - np.exp(-sigma * g.delta) > st.coarse_occupancy
    dense = ndimage.binary_dilation(dense, np.ones((3, 3, 3), bool))
    fine = dense.repeat(f, 0).repeat(f, 1).repeat(f, 2)[: g.shape[0], : g.shape[1], : g.shape[2]]
    return np.argwhere(hull & fine)


def extract_frame(
    model: nn.Module, feats: torch.Tensor, w2c: np.ndarray, K: np.ndarray, masks: np.ndarray,
    image_size: tuple[int, int], st: ExtractSettings,
) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:  # fmt: skip
    """Points (P, 3) float32 and labels (P,) uint8 of one frame from the field conditioned
    on ``feats`` (its input views, cameras ``w2c`` (V, 4, 4) and ``K`` (V, 3, 3), masks
    (V, H, W)), and counts of the cells each test kept."""
    dev = feats.device
    w2c_t, K_t = torch.from_numpy(w2c).to(dev), torch.from_numpy(K).to(dev)
    idx = candidate_cells(model, feats, w2c_t, K_t, image_size, w2c, K, masks, st)
    pts = st.grid.centres(idx)
    sigma, labels = query_field(model, feats, w2c_t, K_t, image_size, pts, st.chunk)
    bar = np.where(labels >= CUBE0, st.threshold if st.cube_threshold is None else st.cube_threshold, st.threshold)
    keep = (1.0 - np.exp(-sigma * st.grid.delta) > bar) & (labels != BACKGROUND) & (labels != SHAPE)
    pts, labels = pts[keep], labels[keep]
    if st.cube_votes:
        labels = vote_cube_labels(pts, labels, w2c, K, masks, st.cube_vote_dilation)
    out_p, out_l = [], []
    for lab in np.unique(labels):
        sel = np.flatnonzero(labels == lab)
        pick = farthest_points(pts[sel], sample_count(len(sel), st.fps_ratio, st.min_points))
        out_p.append(pts[sel[np.sort(pick)]])
        out_l.append(np.full(len(pick), lab, np.uint8))
    stats = {"queried": len(idx), "occupied": int(keep.sum())}
    if not out_p:
        return np.zeros((0, 3), np.float32), np.zeros(0, np.uint8), stats
    return np.concatenate(out_p), np.concatenate(out_l), stats
