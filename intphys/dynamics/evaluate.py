"""Evaluation of the dynamics module: open-loop rollouts of every test trajectory by the
model and the trivial predictors, their Chamfer curves, the rollouts' store and a GIF."""

from __future__ import annotations

import csv
import io
import os
import warnings
from pathlib import Path

import numpy as np
import zarr

from intphys.dynamics.data import Episode
from intphys.dynamics.model import DynamicsNet
from intphys.dynamics.rollout import PREDICTORS, Frames, curves, rollout, rollout_follow_shape, rollout_static
from intphys.dynamics.train import StepSettings
from intphys.points.plots import draw_points
from intphys.points.store import write_points_trajectory
from intphys.render.run import _atomic_image


def predict(name: str, model: DynamicsNet, ep: Episode, st: StepSettings, start: int) -> Frames:
    if name == "model":
        return rollout(model, ep, st, start)
    if name == "static":
        return rollout_static(ep, start)
    return rollout_follow_shape(ep, start)


def first_frame_with_points(ep: Episode) -> int | None:
    """Where a rollout starts: the first frame (0 unless extraction found nothing there)."""
    return next((f for f, (pts, _) in enumerate(ep.frames) if len(pts)), None)


def evaluate_split(
    model: DynamicsNet, episodes: list[Episode], st: StepSettings, store: zarr.Group | None = None
) -> tuple[dict, dict[str, np.ndarray], dict[str, Frames]]:
    """Horizon-mean Chamfer per predictor and target, the mean curve per step (rows:
    steps 1..F-1) and the rollouts of the first episode; the model's rollouts go to
    ``store`` when given."""
    per: dict[str, list[np.ndarray]] = {}
    first: dict[str, Frames] = {}
    starts = []
    empty = (np.zeros((0, 3), np.float32), np.zeros(0, np.uint8))
    for i, ep in enumerate(episodes):
        start = first_frame_with_points(ep)
        starts.append(start)
        for name in PREDICTORS:
            # before the start (or without any points) the rollout holds no points
            frames = [empty] * ep.length if start is None else [empty] * start + predict(name, model, ep, st, start)
            if i == 0:
                first[name] = frames
            if name == "model" and store is not None:
                write_points_trajectory(store, ep.traj_id, {"setting": ep.setting, "split": ep.split,
                                                            "start": start}, frames)  # fmt: skip
            if start is None:
                continue
            for target, c in curves(ep, frames[start:], start).items():  # indexed by steps since the start
                per.setdefault(f"{name}/{target}", []).append(np.pad(c, (0, start), constant_values=np.nan))
    horizon = max((ep.length for ep in episodes), default=1) - 1
    ids = [ep.traj_id for ep, s in zip(episodes, starts, strict=True) if s is not None]
    summary, mean_curves = summarise_curves(per, PREDICTORS, horizon, ids)
    summary["trajectories"] = len(episodes)
    summary["trajectories_without_points"] = sum(s is None for s in starts)
    summary["trajectories_starting_later"] = sum(s is not None and s > 0 for s in starts)
    return summary, mean_curves, first


def summarise_curves(per: dict[str, list[np.ndarray]], predictors: tuple[str, ...], horizon: int,
                     ids: list[str] | None = None) -> tuple[dict, dict[str, np.ndarray]]:  # fmt: skip
    """Per-trajectory curves ``per["<predictor>/<target>"]`` (NaN-padded, indexed by
    steps since each rollout's start) -> per predictor and target the horizon mean, the
    mean of each trajectory's final value and the steps with a value; and the mean
    curve per step. Every predictor gets both targets, NaN where nothing had points.
    With ``ids`` (the trajectories of the curves' rows, in order) each predictor and
    target also gets its trajectories' own horizon means (``per_trajectory``, None
    where a trajectory had no value), listed beside them as ``trajectory_ids``: what a
    paired comparison of two predictors needs (``intphys.metrics.paired``). Lists, so
    ``dvc metrics show`` leaves them out."""
    for name in predictors:
        for target in ("extracted", "truth"):
            per.setdefault(f"{name}/{target}", [np.full(horizon, np.nan)] * max(1, len(ids or ())))
    summary: dict = {}
    if ids is not None:
        summary["trajectory_ids"] = list(ids)
    mean_curves = {}
    for key, cs in per.items():
        arr = np.stack(cs)  # (trajectories, steps since the start), NaN-padded
        with warnings.catch_warnings():  # a step no trajectory reaches has no mean: NaN, said in the CSV as ""
            warnings.simplefilter("ignore", RuntimeWarning)
            mean_curves[key] = np.nanmean(arr, 0)
        name, target = key.split("/")
        finite = np.isfinite(arr)
        last = [row[f][-1] for row, f in zip(arr, finite, strict=True) if f.any()]  # each trajectory's final value
        summary.setdefault(name, {})[target] = {
            "chamfer_mean": float(np.nanmean(arr)) if finite.any() else None,
            "chamfer_last": float(np.mean(last)) if last else None,
            "steps_with_value": int(finite.sum()),
        }
        if ids is not None:
            if ids and len(arr) != len(ids):
                raise ValueError(f"summarise_curves: {len(arr)} curves of {key} for {len(ids)} trajectories")
            summary[name][target]["per_trajectory"] = [float(np.mean(row[f])) if f.any() else None
                                                       for row, f in zip(arr, finite, strict=True)] if ids else []
    return summary, mean_curves


def write_curves_csv(path: str | Path, mean_curves: dict[str, np.ndarray]) -> None:
    """step, then one column per predictor and target (e.g. model_truth)."""
    keys = sorted(mean_curves)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["step", *(k.replace("/", "_") for k in keys)])
    steps = len(next(iter(mean_curves.values()))) if keys else 0
    for s in range(steps):
        w.writerow([s + 1, *(f"{mean_curves[k][s]:.6g}" if np.isfinite(mean_curves[k][s]) else "" for k in keys)])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(buf.getvalue())
    os.replace(tmp, path)


def write_rollout_gif(path: str | Path, ep: Episode, rollouts: dict[str, Frames], w2c: np.ndarray, K: np.ndarray,
                      size: int, fps: float, scale: int = 4) -> None:  # fmt: skip
    """Per frame, seen by one camera: the simulator's particles | the extracted points |
    the model's rollout | the best trivial predictor's (follow_shape)."""
    import cv2
    import imageio.v3 as iio

    panels = ["truth", "extracted", "model", "follow_shape"]
    frames = []
    for f in range(ep.length):
        row = []
        for name in panels:
            if name == "truth":
                img = draw_points(ep.truth[f], ep.truth_labels, w2c, K, size, scale)
            elif name == "extracted":
                img = draw_points(*ep.frames[f], w2c, K, size, scale)
            else:
                img = draw_points(*rollouts[name][f], w2c, K, size, scale)
            cv2.putText(img, name, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
            row += [img, np.full((size * scale, 4, 3), 160, np.uint8)]
        frames.append(np.concatenate(row[:-1], 1))
    _atomic_image(Path(path), lambda t: iio.imwrite(t, np.stack(frames), extension=".gif", duration=1000.0 / fps,
                                                    loop=0))  # fmt: skip
