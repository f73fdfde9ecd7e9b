"""Graphs over one frame: the object points (fluid, cube k, granular) and the points of
the actuated and static shapes within reach, with edges between points closer than the
radius delta (the paper's "Graph building").

Shapes only send: their next state is known, so no message needs to reach them. Every
edge is (receiver, sender); both directions of an object-object pair are edges.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from intphys.labels import CUBE0, FLUID, GRANULAR

# node classes: the material attribute a_i^v, and the ends of an edge's type a_ij^e
FLUID_CLASS, GRANULAR_CLASS, RIGID_CLASS, SHAPE_CLASS = 0, 1, 2, 3
CLASSES = 4
EDGE_TYPES = CLASSES * CLASSES


def label_class(labels: np.ndarray) -> np.ndarray:
    """Node class of each contract label (fluid, granular, cube k)."""
    out = np.full(len(labels), -1, np.int64)
    out[labels == FLUID] = FLUID_CLASS
    out[labels == GRANULAR] = GRANULAR_CLASS
    out[labels >= CUBE0] = RIGID_CLASS
    if (out < 0).any():
        raise ValueError(f"label_class: labels {sorted(set(labels[out < 0].tolist()))} are not objects")
    return out


def radius_edges(x: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
    """(receivers, senders) of every ordered pair of distinct points at distance <= r."""
    pairs = cKDTree(x).query_pairs(r, output_type="ndarray").astype(np.int64).reshape(-1, 2)
    return np.concatenate([pairs[:, 0], pairs[:, 1]]), np.concatenate([pairs[:, 1], pairs[:, 0]])


def radius_edges_naive(x: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
    rec, snd = [], []
    for i in range(len(x)):
        for j in range(len(x)):
            if i != j and np.sqrt(((x[i] - x[j]) ** 2).sum()) <= r:
                rec.append(i)
                snd.append(j)
    return np.array(rec, np.int64), np.array(snd, np.int64)


def cross_edges(x: np.ndarray, y: np.ndarray, r: float, tree: cKDTree | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(i, j) of every point i of x and j of y at distance <= r; ``tree``: y's KD-tree,
    where the caller has built it already."""
    if len(x) == 0 or len(y) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    near = (tree if tree is not None else cKDTree(y)).query_ball_point(x, r)
    i = np.repeat(np.arange(len(x)), [len(n) for n in near])
    j = np.fromiter((k for n in near for k in n), np.int64, count=len(i))
    return i.astype(np.int64), j


@dataclass
class Graph:
    """One frame's graph; object nodes first (0..objects-1), then shape nodes."""

    pos: torch.Tensor  # (N, 3) positions at t
    history: torch.Tensor  # (N, H, 3) past displacements, newest first (zeros without correspondence)
    next_disp: torch.Tensor  # (N, 3) known displacement to t+1 (shapes), prior one (objects; zeros without one)
    cls: torch.Tensor  # (N,) node class
    instance: torch.Tensor  # (N,) rigid body index, -1 otherwise
    receivers: torch.Tensor  # (E,)
    senders: torch.Tensor  # (E,)
    objects: int  # object nodes

    @property
    def nodes(self) -> int:
        return len(self.pos)


def build_graph(
    points: torch.Tensor, labels: np.ndarray, history: torch.Tensor, shape_pos: np.ndarray,
    shape_history: np.ndarray, shape_next: np.ndarray, radius: float, base_motion: bool = False,
) -> Graph:  # fmt: skip
    """The graph of object points (P, 3) with contract ``labels`` (P,) and history
    (P, H, 3), and the shapes' points (M, 3) with their history (M, H, 3) and next
    displacement (M, 3); only shape points within ``radius`` of an object point enter.
    With ``base_motion`` each object point's ``next_disp`` is that of the shape point
    nearest it, at any distance (the container that carries it), else zero.
    Edges are found on the detached positions: the graph is not differentiated."""
    x, y = points.detach().cpu().numpy().astype(np.float64), shape_pos.astype(np.float64)
    tree = cKDTree(y) if len(x) and len(y) else None  # one tree for the edges and the base motion
    base = np.zeros((len(x), 3), np.float32)
    if base_motion and tree is not None:
        base = shape_next[tree.query(x)[1]].astype(np.float32)
    rec, snd = radius_edges(x, radius)
    oi, sj = cross_edges(x, y, radius, tree)
    used, sj = np.unique(sj, return_inverse=True)
    p = len(points)
    receivers = np.concatenate([rec, oi])
    senders = np.concatenate([snd, p + sj.reshape(-1)])
    dev, dt = points.device, points.dtype
    obj_cls = label_class(labels)
    inst = np.where(labels >= CUBE0, labels.astype(np.int64) - CUBE0, -1)
    m = len(used)
    return Graph(
        pos=torch.cat([points, torch.as_tensor(shape_pos[used], dtype=dt, device=dev)]),
        history=torch.cat([history, torch.as_tensor(shape_history[used], dtype=dt, device=dev)]),
        next_disp=torch.cat([torch.as_tensor(base, dtype=dt, device=dev),
                             torch.as_tensor(shape_next[used], dtype=dt, device=dev)]),  # fmt: skip
        cls=torch.as_tensor(np.concatenate([obj_cls, np.full(m, SHAPE_CLASS)]), device=dev),
        instance=torch.as_tensor(np.concatenate([inst, np.full(m, -1)]), device=dev),
        receivers=torch.as_tensor(receivers, device=dev),
        senders=torch.as_tensor(senders, device=dev),
        objects=p,
    )


def batch_graphs(graphs: list[Graph]) -> tuple[Graph, list[slice]]:
    """One graph of several disjoint ones, and the rows of each graph's object nodes in
    it; rigid bodies of different graphs get different instance indices."""
    keys = ("pos", "history", "next_disp", "cls")
    parts: dict[str, list[torch.Tensor]] = {k: [getattr(g, k) for g in graphs] for k in keys}
    instance, rec, snd, slices = [], [], [], []
    off = inst_off = 0
    for g in graphs:
        instance.append(torch.where(g.instance >= 0, g.instance + inst_off, g.instance))
        if (g.instance >= 0).any():
            inst_off += int(g.instance.max()) + 1
        rec.append(g.receivers + off)
        snd.append(g.senders + off)
        slices.append(slice(off, off + g.objects))
        off += g.nodes
    cat = {k: torch.cat(v) for k, v in parts.items()}
    batch = Graph(**cat, instance=torch.cat(instance), receivers=torch.cat(rec), senders=torch.cat(snd),
                  objects=sum(g.objects for g in graphs))  # fmt: skip
    return batch, slices
