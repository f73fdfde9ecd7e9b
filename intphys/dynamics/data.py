"""Trajectories as the dynamics module sees them: the extracted points of every frame,
the shapes' known points, and (for evaluation, or the correspondence upper bound) the
simulator's particles."""

from __future__ import annotations

from dataclasses import dataclass, field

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
    shape_index: np.ndarray | None = None
    """(M,) which shape each of ``shapes``' points lies on; None: one shape."""
    boxes: np.ndarray | None = None
    """(B, 7) the shapes as boxes in their own frames (shape index, centre, half extents)."""
    poses: np.ndarray | None = None
    """(F, S, 4, 4) each shape's world-from-shape transform per frame (with ``boxes``:
    the walls ``dynamics.shape_walls`` keeps rollout points off)."""
    _thinned: dict[float, np.ndarray] = field(default_factory=dict, repr=False, compare=False)

    @property
    def length(self) -> int:
        return len(self.frames)

    def graph_shapes(self, spacing: float) -> np.ndarray:
        """(F, M', 3) the shapes' points the graph uses at ``spacing`` (all when <= 0)."""
        if spacing <= 0:
            return self.shapes
        if spacing not in self._thinned:
            rows = thin_shape_points(self.shapes[0], self.shape_index, spacing)
            self._thinned[spacing] = np.ascontiguousarray(self.shapes[:, rows])
        return self._thinned[spacing]

    def shape_state(self, t: int, history: int, spacing: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The graph's shape points at t (M, 3) (thinned to ``spacing``), their past
        displacements (M, H, 3), newest first (zero before the first frame: the scene
        starts at rest), and the known displacement to t + 1 (M, 3)."""
        track = self.graph_shapes(spacing)
        return track[t], displacement_history(track, t, history), next_displacement(track, t)

    def point_history(self, t: int, history: int) -> np.ndarray:
        """(P, H, 3) past displacements of frame t's points: zero without correspondence
        (the paper's setting), the tracked particles' own with it."""
        if self.track is None:
            return np.zeros((len(self.frames[t][0]), history, 3), np.float32)
        return displacement_history(self.track, t, history)


def rotation_z(angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` (radians) about the vertical axis z."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], np.float32)


def rotate_episode(ep: Episode, rot: np.ndarray, shape_spacing: float) -> Episode:
    """The episode turned by ``rot`` about the vertical axis through the origin: every
    point, shape point and track, with the shapes thinned on the unturned episode (the
    thinning's cells are axis-aligned, so thinning after turning would pick other rows).
    Gravity is along -z, so a turned episode is as physical as the original."""

    def turn(a: np.ndarray) -> np.ndarray:
        return (a @ rot.T).astype(a.dtype, copy=False)

    out = Episode(ep.traj_id, ep.setting, ep.split, [(turn(pts), lab) for pts, lab in ep.frames], turn(ep.shapes),
                  None if ep.truth is None else turn(ep.truth), ep.truth_labels,
                  None if ep.track is None else turn(ep.track), ep.shape_index, ep.boxes,
                  None if ep.poses is None else turn_poses(ep.poses, rot))  # fmt: skip
    if shape_spacing > 0:
        out._thinned[shape_spacing] = turn(ep.graph_shapes(shape_spacing))
    return out


def turn_poses(poses: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """World-from-shape transforms (..., 4, 4) of a world turned by ``rot`` (3, 3)."""
    r = np.eye(4, dtype=poses.dtype)
    r[:3, :3] = rot
    return (r @ poses).astype(poses.dtype, copy=False)


def thin_shape_points(pos: np.ndarray, shape_index: np.ndarray | None, spacing: float) -> np.ndarray:
    """Sorted rows of ``pos`` (M, 3) keeping, per shape and per cubic cell of side
    ``spacing``, the point nearest the cell's centre; every row when ``spacing`` <= 0.
    The shapes are sampled far more densely (0.03) than the extracted points lie
    (about 0.13), and their points only send messages: a sender per cell carries the
    same motion at a tenth of the edges. Shapes move rigidly, so rows chosen on the
    first frame stay evenly spaced."""
    rows = np.arange(len(pos))
    if spacing <= 0 or len(pos) == 0:
        return rows
    shape = np.zeros(len(pos), np.int64) if shape_index is None else np.asarray(shape_index, np.int64)
    cell = np.floor(pos / spacing).astype(np.int64)
    off = np.linalg.norm(pos - (cell + 0.5) * spacing, axis=1)
    # group by (shape, cell), nearest the centre first, ties by row: the first of each group
    order = np.lexsort((rows, off, cell[:, 2], cell[:, 1], cell[:, 0], shape))
    key = np.column_stack([shape, cell])[order]
    first = np.ones(len(order), bool)
    first[1:] = (key[1:] != key[:-1]).any(1)
    return np.sort(order[first])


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


def split_trajectories(sim: zarr.Group, val_per_setting: int) -> tuple[list[str], list[str], dict[str, list[str]]]:
    """The training, validation and test trajectories of a sim store: validation is the
    last ``val_per_setting`` training trajectories of each setting; the tests are the
    test (``ind``) and Extrapolate (``ood``) ones. The training list is empty when the
    held-out ones would leave a setting without any."""
    ids = trajectory_ids(sim)
    split = {tid: sim[f"trajectories/{tid}"].attrs["split"] for tid in ids}
    tests = {"ind": [t for t in ids if split[t] == "test"], "ood": [t for t in ids if split[t] == "extrapolate"]}
    by_setting: dict[str, list[str]] = {}
    for tid in ids:
        if split[tid] == "train":
            by_setting.setdefault(sim[f"trajectories/{tid}"].attrs["setting"], []).append(tid)
    if any(len(v) <= val_per_setting for v in by_setting.values()):
        return [], [], tests
    k = val_per_setting
    val_ids = [t for v in by_setting.values() for t in v[len(v) - k:]]
    train_ids = [t for v in by_setting.values() for t in v[: len(v) - k]]
    return train_ids, val_ids, tests


def load_episodes(points: zarr.Group, sim: zarr.Group, ids: list[str] | None = None,
                  truth: bool = False) -> list[Episode]:  # fmt: skip
    """Episodes of ``ids`` (default: every trajectory), with the simulator's particles
    when ``truth``."""
    out = []
    for tid in ids if ids is not None else trajectory_ids(sim):
        s = sim[f"trajectories/{tid}"]
        ep = Episode(tid, s.attrs["setting"], s.attrs["split"], read_points(points, tid), s["shapes/position"][...],
                     shape_index=s["shapes/shape_index"][...], boxes=s["shapes/boxes"][...],
                     poses=s["shapes/pose"][...])  # fmt: skip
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
    return Episode(ep.traj_id, ep.setting, ep.split, frames, ep.shapes, ep.truth, ep.truth_labels, track=track,
                   shape_index=ep.shape_index, boxes=ep.boxes, poses=ep.poses)  # fmt: skip
