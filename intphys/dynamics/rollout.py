"""Open-loop rollouts over a whole trajectory, the two trivial predictors they are
measured against, and Chamfer curves against the extracted points and the simulator's
particles."""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

from intphys.dynamics.data import Episode
from intphys.dynamics.model import DynamicsNet
from intphys.dynamics.train import StepSettings, initial_state, model_step
from intphys.metrics.pointsets import chamfer_np

Frames = list[tuple[np.ndarray, np.ndarray]]

PREDICTORS = ("model", "static", "follow_shape")
"""Learned; "nothing moves"; "every point moves with its nearest shape point"."""


@torch.no_grad()
def rollout(model: DynamicsNet, ep: Episode, st: StepSettings, start: int = 0) -> Frames:
    """(points, labels) of frames start..F-1: the points of frame ``start`` stepped by the
    model, each prediction fed back in, the shapes at their known states."""
    state = initial_state(ep, start, st.history, str(next(model.parameters()).device),
                          tracked=st.tracked_history)
    out = [(state.pos.cpu().numpy().copy(), state.labels)]
    for t in range(start, ep.length - 1):
        if len(state.pos):
            state = model_step(model, [state], [ep], [t], st)[0]
        out.append((state.pos.cpu().numpy().copy(), state.labels))
    return out


def rollout_static(ep: Episode, start: int = 0) -> Frames:
    """Nothing moves."""
    return [ep.frames[start]] * (ep.length - start)


def rollout_follow_shape(ep: Episode, start: int = 0) -> Frames:
    """Every point moves as the shape point nearest to it at each step."""
    pts, labels = ep.frames[start]
    pts = pts.astype(np.float32).copy()
    out = [(pts.copy(), labels)]
    for t in range(start, ep.length - 1):
        if len(pts):
            _, j = cKDTree(ep.shapes[t]).query(pts)
            pts = pts + (ep.shapes[t + 1][j] - ep.shapes[t][j])
        out.append((pts.copy(), labels))
    return out


def chamfer_per_object(pred: tuple[np.ndarray, np.ndarray], target: tuple[np.ndarray, np.ndarray]) -> float:
    """Mean over the objects of ``target`` of the Chamfer distance L_c between the
    predicted and target points of that object; NaN when no object is on both sides."""
    (pp, pl), (tp, tl) = pred, target
    values = [chamfer_np(pp[pl == lab], tp[tl == lab]) for lab in np.unique(tl) if (pl == lab).any()]
    values = [v for v in values if np.isfinite(v)]
    return float(np.mean(values)) if values else float("nan")


def curves(ep: Episode, frames: Frames, start: int = 0) -> dict[str, np.ndarray]:
    """Chamfer per step (frames start+1..F-1) against the extracted points and, where the
    episode has them, the simulator's particles."""
    out = {"extracted": np.array([chamfer_per_object(frames[k], ep.frames[start + k])
                                  for k in range(1, len(frames))])}  # fmt: skip
    if ep.truth is not None:
        out["truth"] = np.array([chamfer_per_object(frames[k], (ep.truth[start + k], ep.truth_labels))
                                 for k in range(1, len(frames))])  # fmt: skip
    return out
