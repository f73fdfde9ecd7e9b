"""Frames of the render store as training batches: input views, target rays, truth.

A frame of one trajectory is one scene for the perception module: it is encoded from
its ``input_views`` and supervised on rays of the other views. Every ``val_frame_stride``-
th frame of the training trajectories is held out for validation.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
import zarr

PRELOAD_BYTES = 4 << 30  # stores smaller than this are read into memory once


@dataclass(frozen=True)
class FrameRef:
    traj: str
    frame: int


class FrameSource:
    """rgb and masks of frames of one render store, read once into memory when small."""

    def __init__(self, root: zarr.Group, trajs: list[str]) -> None:
        self.root = root
        self.trajs = trajs
        g = root[f"trajectories/{trajs[0]}/rgb"]
        self.frames, self.views, self.height, self.width = g.shape[:4]
        size = len(trajs) * g.nbytes * 4 // 3
        self.cache: dict[str, tuple[np.ndarray, np.ndarray]] | None = None
        if size <= PRELOAD_BYTES:
            self.cache = {t: (root[f"trajectories/{t}/rgb"][...], root[f"trajectories/{t}/mask"][...]) for t in trajs}

    def get(self, ref: FrameRef) -> tuple[np.ndarray, np.ndarray]:
        """rgb (V, H, W, 3) and mask (V, H, W) uint8 of one frame."""
        if self.cache is not None:
            rgb, mask = self.cache[ref.traj]
            return rgb[ref.frame], mask[ref.frame]
        g = self.root[f"trajectories/{ref.traj}"]
        return g["rgb"][ref.frame], g["mask"][ref.frame]


def split_trajectories(root: zarr.Group) -> dict[str, list[str]]:
    """Trajectory ids by split (train, test, extrapolate), in store order."""
    out: dict[str, list[str]] = {"train": [], "test": [], "extrapolate": []}
    for tid in sorted(root["trajectories"].group_keys()):
        out[root[f"trajectories/{tid}"].attrs["split"]].append(tid)
    return out


def train_val_frames(trajs: list[str], frames: int, stride: int) -> tuple[list[FrameRef], list[FrameRef]]:
    train = [FrameRef(t, f) for t in trajs for f in range(frames) if f % stride]
    val = [FrameRef(t, f) for t in trajs for f in range(0, frames, stride)]
    return train, val


@dataclass
class Batch:
    images: torch.Tensor  # (B, Vin, 3, H, W) float in [0, 1]
    masks: torch.Tensor  # (B, Vin, H, W) long contract labels of the input views
    pixels: torch.Tensor  # (B, R, 2) long (column, row)
    views: torch.Tensor  # (B, R) long: the target view of each ray
    rgb: torch.Tensor  # (B, R, 3) float in [0, 1]
    labels: torch.Tensor  # (B, R) long contract labels

    def to(self, device: torch.device | str) -> Batch:
        return Batch(*(getattr(self, f.name).to(device) for f in dataclasses.fields(self)))


def make_batch(
    source: FrameSource, refs: list[FrameRef], input_views: tuple[int, ...], rays: int, foreground: float,
    rng: np.random.Generator,
) -> Batch:  # fmt: skip
    """Input images of each frame and ``rays`` random rays of its target views, a share
    ``foreground`` of them through pixels whose mask is not background."""
    targets = [v for v in range(source.views) if v not in input_views]
    imgs, masks, pix, views, cols, labs = [], [], [], [], [], []
    for ref in refs:
        rgb, mask = source.get(ref)
        imgs.append(rgb[list(input_views)])
        masks.append(mask[list(input_views)])
        tmask = mask[targets]  # (T, H, W)
        n_fg = int(round(rays * foreground))
        fg = np.flatnonzero(tmask.ravel() > 0)
        pick_fg = rng.choice(fg, n_fg) if len(fg) and n_fg else np.zeros(0, int)
        pick = np.concatenate([pick_fg, rng.integers(0, tmask.size, rays - len(pick_fg))])
        t, r, c = np.unravel_index(pick, tmask.shape)
        v = np.asarray(targets)[t]
        pix.append(np.stack([c, r], -1))
        views.append(v)
        cols.append(rgb[v, r, c])
        labs.append(mask[v, r, c])
    images = torch.from_numpy(np.stack(imgs)).permute(0, 1, 4, 2, 3).float() / 255.0
    return Batch(
        images=images,
        masks=torch.from_numpy(np.stack(masks)).long(),
        pixels=torch.from_numpy(np.stack(pix)).long(),
        views=torch.from_numpy(np.stack(views)).long(),
        rgb=torch.from_numpy(np.stack(cols)).float() / 255.0,
        labels=torch.from_numpy(np.stack(labs)).long(),
    )
