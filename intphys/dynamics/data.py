"""Trajectories as the dynamics module sees them: the extracted points of every frame,
the shapes' known points, and (for evaluation, or the correspondence upper bound) the
simulator's particles."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import zarr

from intphys.io.sim import trajectory_ids
from intphys.points.fps import farthest_points
from intphys.points.run import true_labels
from intphys.points.store import read_points


@dataclass
class Episode:
    traj_id: str
    setting: str
    split: str
    frames: list[tuple[np.ndarray, np.ndarray]]
    """(points (P_f, 3), labels (P_f,)) of every frame: what the model learns from."""
    shapes: np.ndarray
    """(F, M, 3) points on the actuated and static shapes (known states)."""
    truth: np.ndarray | None = None
    """(F, N, 3) the simulator's particles, for evaluation."""
    truth_labels: np.ndarray | None = None
    """(N,) their contract labels."""
    track: np.ndarray | None = None
    """(F, P, 3) when ``frames`` are tracked particles (the same rows in every frame):
    the correspondence upper bound; None in the paper's setting."""

    @property
    def length(self) -> int:
        return len(self.frames)

    def shape_state(self, t: int, history: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The shapes' points at t (M, 3), their past displacements (M, H, 3), newest
        first (zero before the first frame: the scene starts at rest), and the known
        displacement to t + 1 (M, 3)."""
        return self.shapes[t], displacement_history(self.shapes, t, history), next_displacement(self.shapes, t)

    def point_history(self, t: int, history: int) -> np.ndarray:
        """(P, H, 3) past displacements of frame t's points: zero without correspondence
        (the paper's setting), the tracked particles' own with it."""
        if self.track is None:
            return np.zeros((len(self.frames[t][0]), history, 3), np.float32)
        return displacement_history(self.track, t, history)


def displacement_history(track: np.ndarray, t: int, history: int) -> np.ndarray:
    """(N, H, 3): track[t - k] - track[t - k - 1] for k < H, zero before frame 0."""
    out = np.zeros((track.shape[1], history, 3), np.float32)
    for k in range(history):
        if t - k - 1 >= 0:
            out[:, k] = track[t - k] - track[t - k - 1]
    return out


def next_displacement(track: np.ndarray, t: int) -> np.ndarray:
    """(N, 3): track[t + 1] - track[t]; zero at the last frame."""
    if t + 1 >= len(track):
        return np.zeros(track.shape[1:], np.float32)
    return (track[t + 1] - track[t]).astype(np.float32)


def load_episodes(points: zarr.Group, sim: zarr.Group, ids: list[str] | None = None,
                  truth: bool = False) -> list[Episode]:  # fmt: skip
    """Episodes of ``ids`` (default: every trajectory), with the simulator's particles
    when ``truth``."""
    out = []
    for tid in ids if ids is not None else trajectory_ids(sim):
        s = sim[f"trajectories/{tid}"]
        ep = Episode(tid, s.attrs["setting"], s.attrs["split"], read_points(points, tid), s["shapes/position"][...])
        if truth:
            ep.truth = s["particles/position"][...]
            ep.truth_labels = true_labels(s["particles/material"][...], s["particles/instance"][...])
        out.append(ep)
    return out


def tracked_particles(ep: Episode, min_points: int) -> Episode:
    """The correspondence upper bound's episode: per object, the simulator's particles
    subsampled by farthest point sampling (on the first frame) to the mean number of
    extracted points of that object, tracked through every frame."""
    if ep.truth is None or ep.truth_labels is None:
        raise ValueError(f"trajectory {ep.traj_id}: tracked_particles needs the simulator's particles")
    rows = []
    for lab in np.unique(ep.truth_labels):
        members = np.nonzero(ep.truth_labels == lab)[0]
        counts = [int((f[1] == lab).sum()) for f in ep.frames]
        n = min(len(members), max(min_points, int(round(np.mean(counts)))))
        rows.append(members[farthest_points(ep.truth[0, members].astype(np.float32), n)])
    rows_a = np.sort(np.concatenate(rows))
    labels = ep.truth_labels[rows_a]
    track = np.ascontiguousarray(ep.truth[:, rows_a])
    frames = [(track[f], labels) for f in range(len(track))]
    return Episode(ep.traj_id, ep.setting, ep.split, frames, ep.shapes, ep.truth, ep.truth_labels, track=track)
