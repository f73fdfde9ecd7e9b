"""Rendering whole trajectories, the mask metrics and the previews."""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from intphys import labels as L
from intphys.config import Params
from intphys.io.sim import MATERIAL_FLUID, MATERIAL_GRANULAR
from intphys.render.cameras import camera_rig
from intphys.render.colour_prior import colour_mask, iou_counts, prior_ranges

if TYPE_CHECKING:
    from intphys.render.renderer import FrameRenderer


def scene_cameras(p: Params, scene: str) -> tuple[np.ndarray, np.ndarray, int]:
    """(world_to_camera (V, 4, 4), intrinsics (V, 3, 3), image side) at the current scale."""
    size = p.render.image_size[p.scale]
    w2c, K = camera_rig(p.render.cameras[scene], p.render.views, size)
    return w2c, K, size


def set_rasteriser_threads(threads: int) -> None:
    """llvmpipe reads LP_NUM_THREADS when the GL context is made: set it first."""
    os.environ["LP_NUM_THREADS"] = str(threads)
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


def make_renderer(p: Params, scene: str) -> FrameRenderer:
    from intphys.render.renderer import FrameRenderer

    w2c, K, size = scene_cameras(p, scene)
    look = p.render.appearance
    return FrameRenderer(size, size, w2c, K, look, p.scenes.get(scene).table_size_xy, look.shape_opacity[scene],
                         look.supersampling[scene])  # fmt: skip


def render_trajectory(p: Params, scene: str, traj: dict, renderer: FrameRenderer) -> dict[str, np.ndarray]:
    """rgb (F, V, H, W, 3), mask and segmentation (F, V, H, W) of one sim trajectory."""
    renderer.begin(traj)
    frames = len(traj["particles/position"])
    rgb, seg = zip(*(renderer.render(f) for f in range(frames)), strict=True)
    rgb, seg = np.stack(rgb), np.stack(seg)
    return {"rgb": rgb, "mask": colour_mask(rgb, prior_ranges(p.render.colour_prior, scene)), "segmentation": seg}


def trajectory_labels(traj: dict) -> list[int]:
    """The labels a trajectory's images can hold (background aside)."""
    mat = np.asarray(traj["particles/material"])
    inst = np.asarray(traj["particles/instance"])
    out = [L.SHAPE]
    if (mat == MATERIAL_FLUID).any():
        out.append(L.FLUID)
    if (mat == MATERIAL_GRANULAR).any():
        out.append(L.GRANULAR)
    out += [L.cube_label(int(k)) for k in np.unique(inst[inst >= 0])]
    return sorted(out)


def mask_counts(images: dict[str, np.ndarray], labels: list[int]) -> dict[int, tuple[int, int]]:
    return iou_counts(images["mask"], images["segmentation"], labels)


def iou_summary(counts_by_split: dict[str, dict[int, list[int]]]) -> dict:
    """{"all": {label: IoU}, "<split>": {...}} from accumulated (intersection, union)."""

    def table(counts: dict[int, list[int]]) -> dict[str, float]:
        return {L.label_name(k): (i / u if u else 1.0) for k, (i, u) in sorted(counts.items())}

    total: dict[int, list[int]] = {}
    for counts in counts_by_split.values():
        for k, (i, u) in counts.items():
            t = total.setdefault(k, [0, 0])
            t[0] += i
            t[1] += u
    return {"all": table(total), **{s: table(c) for s, c in sorted(counts_by_split.items())}}


# --- previews ----------------------------------------------------------------------
PALETTE = np.zeros((256, 3), np.uint8)
PALETTE[L.FLUID], PALETTE[L.GRANULAR], PALETTE[L.SHAPE] = (40, 110, 230), (230, 140, 40), (160, 80, 210)
PALETTE[L.CUBE0 : L.CUBE0 + 4] = [(230, 40, 40), (40, 200, 60), (240, 220, 40), (40, 220, 220)]


def colourise(labels: np.ndarray) -> np.ndarray:
    return PALETTE[labels]


def mosaic(views: np.ndarray, cols: int = 3) -> np.ndarray:
    """(V, H, W, 3) -> one image of the views in rows of ``cols`` (blank cells black)."""
    v, h, w, c = views.shape
    rows = -(-v // cols)
    out = np.zeros((rows * h, cols * w, c), views.dtype)
    for i in range(v):
        r, k = divmod(i, cols)
        out[r * h : (r + 1) * h, k * w : (k + 1) * w] = views[i]
    return out


def _atomic_image(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}{path.suffix}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_mosaic_gif(path: str | Path, rgb: np.ndarray, fps: float) -> None:
    """All views of a trajectory (F, V, H, W, 3) as an animated 2 x 3 mosaic."""
    import imageio.v3 as iio

    frames = np.stack([mosaic(f) for f in rgb])
    _atomic_image(Path(path), lambda t: iio.imwrite(t, frames, extension=".gif", duration=1000.0 / fps, loop=0))


def write_mask_grid(
    path: str | Path, images: dict[str, np.ndarray], frames: int, views: tuple[int, ...] = (0, 3)
) -> None:
    """A PNG: one row per frame (evenly spaced), rgb | mask | true segmentation for each
    of ``views``, 2-pixel white gutters."""
    import imageio.v3 as iio

    rgb, mask, seg = images["rgb"], images["mask"], images["segmentation"]
    idx = np.unique(np.linspace(0, len(rgb) - 1, frames).round().astype(int))
    h, w = rgb.shape[2:4]
    gap = np.full((h, 2, 3), 255, np.uint8)
    rows = []
    for f in idx:
        cells = []
        for v in views:
            cells += [rgb[f, v], gap, colourise(mask[f, v]), gap, colourise(seg[f, v]), gap, gap]
        rows.append(np.concatenate(cells[:-2], 1))
        rows.append(np.full((2, rows[-1].shape[1], 3), 255, np.uint8))
    grid = np.concatenate(rows[:-1], 0)
    _atomic_image(Path(path), lambda t: iio.imwrite(t, grid, extension=".png"))
