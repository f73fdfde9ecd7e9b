"""Held-out-view reconstruction metrics of the perception module (the paper's Table 1):
MSE on 0-255 pixel values and SSIM, against the predictor that always outputs the mean
training image of the view, and a PNG of truth against reconstruction."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from intphys.perception.data import FrameRef, FrameSource
from intphys.perception.model import PixelNeRF, class_to_label
from intphys.perception.rays import pixel_rays, render_rays


@torch.no_grad()
def render_views(
    model: PixelNeRF, images: np.ndarray, masks: np.ndarray, views: list[int], w2c: torch.Tensor, K: torch.Tensor,
    input_views: list[int], bounds: torch.Tensor, samples: int, fine_samples: int = 0, chunk: int = 2048,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Render ``views`` of one frame from its input images (Vin, H, W, 3) and masks (Vin,
    H, W) uint8:
    rgb (len(views), H, W, 3) uint8 and labels (len(views), H, W) uint8 (contract labels)."""
    model.eval()
    dev = next(model.parameters()).device
    w2c, K, bounds = w2c.to(dev), K.to(dev), bounds.to(dev)
    h, w = images.shape[1:3]
    feats = model.encode_frame(images, masks)
    rows, cols = torch.meshgrid(torch.arange(h, device=dev), torch.arange(w, device=dev), indexing="ij")
    pixels = torch.stack([cols.reshape(-1), rows.reshape(-1)], -1)
    rgb_out, lab_out = [], []
    for v in views:
        rgb_parts, lab_parts = [], []
        for s in range(0, len(pixels), chunk):
            px = pixels[s : s + chunk]
            o, d = pixel_rays(px, w2c[v], K[v])
            out = render_rays(model, feats, w2c[input_views], K[input_views], (w, h), o[None], d[None], bounds,
                              samples, None, fine_samples)  # fmt: skip
            rgb_parts.append(out["rgb"][0])
            lab_parts.append(class_to_label(out["labels"][0].argmax(-1)))
        rgb_out.append(torch.cat(rgb_parts).reshape(h, w, 3))
        lab_out.append(torch.cat(lab_parts).reshape(h, w))
    rgb = (torch.stack(rgb_out).clamp(0, 1) * 255.0).round().to(torch.uint8).cpu().numpy()
    return rgb, torch.stack(lab_out).to(torch.uint8).cpu().numpy()


def mse_255(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))


def ssim(a: np.ndarray, b: np.ndarray) -> float:
    """SSIM of two uint8 RGB images (Wang et al. 2004: 11 x 11 Gaussian window, sigma 1.5)."""
    from skimage.metrics import structural_similarity

    return float(structural_similarity(a, b, channel_axis=-1, data_range=255, gaussian_weights=True, sigma=1.5,
                                       use_sample_covariance=False))  # fmt: skip


def mean_images(source: FrameSource, refs: list[FrameRef]) -> np.ndarray:
    """The mean training image of every view (V, H, W, 3), rounded to uint8."""
    acc = np.zeros((source.views, source.height, source.width, 3))
    for ref in refs:
        acc += source.get(ref)[0]
    return np.round(acc / len(refs)).astype(np.uint8)


def eval_refs(source: FrameSource, per_traj: int) -> list[FrameRef]:
    """``per_traj`` evenly spaced frames of every trajectory of ``source``."""
    idx = np.unique(np.linspace(0, source.frames - 1, per_traj + 2)[1:-1].round().astype(int))
    return [FrameRef(t, int(f)) for t in source.trajs for f in idx]


def evaluate_split(
    model: PixelNeRF, source: FrameSource, refs: list[FrameRef], mean_img: np.ndarray, w2c: torch.Tensor,
    K: torch.Tensor, input_views: list[int], bounds: torch.Tensor, samples: int, fine_samples: int = 0,
) -> tuple[dict[str, float], list[tuple[np.ndarray, np.ndarray]]]:  # fmt: skip
    """Metrics over the held-out views of ``refs``, and (truth, reconstruction) pairs."""
    targets = [v for v in range(source.views) if v not in input_views]
    m = {"mse": [], "ssim": [], "mean_image_mse": [], "mean_image_ssim": [], "label_accuracy": []}
    pairs = []
    for ref in refs:
        rgb, mask = source.get(ref)
        pred, lab = render_views(model, rgb[input_views], mask[input_views], targets, w2c, K, input_views, bounds,
                                 samples, fine_samples)  # fmt: skip
        for i, v in enumerate(targets):
            m["mse"].append(mse_255(pred[i], rgb[v]))
            m["ssim"].append(ssim(pred[i], rgb[v]))
            m["mean_image_mse"].append(mse_255(mean_img[v], rgb[v]))
            m["mean_image_ssim"].append(ssim(mean_img[v], rgb[v]))
            m["label_accuracy"].append(float((lab[i] == mask[v]).mean()))
        pairs.append((rgb[targets], pred))
    out = {k: float(np.mean(v)) for k, v in m.items()}
    out["psnr"] = float(10 * np.log10(255.0**2 / max(out["mse"], 1e-12)))
    out["images"] = len(m["mse"])
    return out, pairs


def write_grid(path: str | Path, rows: list[tuple[str, np.ndarray, np.ndarray]]) -> None:
    """A PNG: one row per (name, truth (T, H, W, 3), reconstruction (T, H, W, 3)): the
    held-out views' truth, then their reconstructions, 2-pixel white gutters."""
    import imageio.v3 as iio

    lines = []
    for _, truth, pred in rows:
        cells = [im for pair in zip(truth, pred, strict=True) for im in pair]
        h = cells[0].shape[0]
        gap = np.full((h, 2, 3), 255, np.uint8)
        line = np.concatenate([c for cell in cells for c in (cell, gap)][:-1], 1)
        lines += [line, np.full((2, line.shape[1], 3), 255, np.uint8)]
    grid = np.concatenate(lines[:-1], 0)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}.png")
    iio.imwrite(tmp, grid)
    os.replace(tmp, path)
