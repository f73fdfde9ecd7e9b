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
    rng: np.random.Generator, patches: int = 0, patch: int = 0,
) -> Batch:  # fmt: skip
    """Input images of each frame and ``rays`` rays of its target views: ``patches``
    square patches of ``patch`` pixels a side last (each row by row; for the patch SSIM
    loss), random rays before them, a share ``foreground`` of both through (or centred
    on) pixels whose mask is not background."""
    targets = [v for v in range(source.views) if v not in input_views]
    if patches and not patch <= min(source.height, source.width):
        raise ValueError(f"patches of {patch} pixels do not fit {source.width} x {source.height} images")
    imgs, masks, pix, views, cols, labs = [], [], [], [], [], []
    for ref in refs:
        rgb, mask = source.get(ref)
        imgs.append(rgb[list(input_views)])
        masks.append(mask[list(input_views)])
        tmask = mask[targets]  # (T, H, W)
        fg = np.flatnonzero(tmask.ravel() > 0)
        single = rays - patches * patch * patch
        n_fg = int(round(single * foreground))
        pick_fg = rng.choice(fg, n_fg) if len(fg) and n_fg else np.zeros(0, int)
        pick = np.concatenate([pick_fg, rng.integers(0, tmask.size, single - len(pick_fg))])
        t, r, c = np.unravel_index(pick, tmask.shape)
        if patches:
            pt, pr, pc = patch_pixels(tmask, fg, patches, patch, foreground, rng)
            t, r, c = np.concatenate([t, pt]), np.concatenate([r, pr]), np.concatenate([c, pc])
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


def patch_pixels(
    tmask: np.ndarray, fg: np.ndarray, patches: int, patch: int, foreground: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(target, row, column) of every pixel of ``patches`` square patches of the target
    views' masks ``tmask`` (T, H, W), each row by row, inside the image; each centred,
    with probability ``foreground``, on a random pixel of ``fg`` (flat indices of its
    foreground), else anywhere."""
    _, h, w = tmask.shape
    dr, dc = np.divmod(np.arange(patch * patch), patch)
    out = []
    for _ in range(patches):
        if len(fg) and rng.random() < foreground:
            t, r, c = np.unravel_index(rng.choice(fg), tmask.shape)
            r0, c0 = min(max(r - patch // 2, 0), h - patch), min(max(c - patch // 2, 0), w - patch)
        else:
            t, r0, c0 = rng.integers(0, tmask.shape[0]), rng.integers(0, h - patch + 1), rng.integers(0, w - patch + 1)
        out.append((np.full(patch * patch, t), r0 + dr, c0 + dc))
    return tuple(np.concatenate(a) for a in zip(*out, strict=True))
