"""Evaluation of the baselines: held-out-view reconstruction (the paper's Table 1) for
both, and for NeRF-dy open-loop latent rollouts decoded to points by the same grid
sampling as ours (the paper's dynamics figure)."""

from __future__ import annotations

import numpy as np
import torch
import zarr

from intphys.baselines.models import AutoEncoder, NeRFDy
from intphys.dynamics.data import Episode
from intphys.dynamics.evaluate import first_frame_with_points, summarise_curves
from intphys.dynamics.rollout import Frames, curves
from intphys.perception.data import FrameRef, FrameSource
from intphys.perception.evaluate import mse_255, ssim
from intphys.points.extract import ExtractSettings, extract_frame
from intphys.points.store import write_points_trajectory


@torch.no_grad()
def evaluate_ae_split(
    model: AutoEncoder, source: FrameSource, refs: list[FrameRef], mean_img: np.ndarray, targets: list[int]
) -> tuple[dict[str, float], list[tuple[np.ndarray, np.ndarray]]]:  # fmt: skip
    """The AE's metrics over the held-out views of ``refs`` (as ``perception.evaluate.evaluate_split``)."""
    model.eval()
    m: dict[str, list[float]] = {"mse": [], "ssim": [], "mean_image_mse": [], "mean_image_ssim": []}
    pairs = []
    views = torch.tensor(targets)[None]
    for ref in refs:
        rgb, mask = source.get(ref)
        z = model.encode_frame(rgb[model.input_views], mask[model.input_views])
        pred = model.decode(z, views.to(z.device))[0].permute(0, 2, 3, 1).clamp(0, 1)
        pred = (pred * 255.0).round().to(torch.uint8).cpu().numpy()
        for i, v in enumerate(targets):
            m["mse"].append(mse_255(pred[i], rgb[v]))
            m["ssim"].append(ssim(pred[i], rgb[v]))
            m["mean_image_mse"].append(mse_255(mean_img[v], rgb[v]))
            m["mean_image_ssim"].append(ssim(mean_img[v], rgb[v]))
        pairs.append((rgb[targets], pred))
    out = {k: float(np.mean(v)) for k, v in m.items()}
    out["psnr"] = float(10 * np.log10(255.0**2 / max(out["mse"], 1e-12)))
    out["images"] = len(m["mse"])
    return out, pairs


@torch.no_grad()
def latent_rollout(model: NeRFDy, rgb: np.ndarray, masks: np.ndarray, actions: np.ndarray, start: int,
                   w2c: np.ndarray, K: np.ndarray, st: ExtractSettings) -> Frames:  # fmt: skip
    """Points (and labels) of frames start..F-1: frame ``start``'s input views encoded,
    the latent stepped by the shapes' known motion, each latent decoded on the grid (no
    masks of the future frames: the hull is every cell some view sees)."""
    model.eval()
    iv = model.input_views
    z = model.encode_frame(rgb[start, iv], masks[start, iv])
    open_masks = np.ones_like(masks[start, iv])
    a = torch.from_numpy(actions).to(z.device)
    a = (a - model.action_mean) / model.action_std
    out = []
    for t in range(start, len(rgb)):
        pts, labels, _ = extract_frame(model, z, w2c[iv], K[iv], open_masks, model.image_size, st)
        out.append((pts, labels))
        z = model.dynamics(z, a[t][None])
    return out


def evaluate_rollouts(
    model: NeRFDy, episodes: list[Episode], render: zarr.Group, actions: dict[str, np.ndarray], w2c: np.ndarray,
    K: np.ndarray, st: ExtractSettings, store: zarr.Group | None = None,
) -> tuple[dict, dict[str, np.ndarray], Frames | None]:  # fmt: skip
    """NeRF-dy's rollouts from the same start frame as ours (the first with extracted
    points): horizon-mean Chamfer against the extracted points and the simulator's
    particles, the mean curves, and the first episode's rollout."""
    per: dict[str, list[np.ndarray]] = {}
    ids = []
    first = None
    empty = (np.zeros((0, 3), np.float32), np.zeros(0, np.uint8))
    for i, ep in enumerate(episodes):
        start = first_frame_with_points(ep)
        if start is None:
            frames = [empty] * ep.length
        else:
            ids.append(ep.traj_id)
            g = render[f"trajectories/{ep.traj_id}"]
            frames = [empty] * start + latent_rollout(model, g["rgb"][...], g["mask"][...], actions[ep.traj_id],
                                                      start, w2c, K, st)  # fmt: skip
            for target, c in curves(ep, frames[start:], start).items():
                per.setdefault(f"nerfdy/{target}", []).append(np.pad(c, (0, start), constant_values=np.nan))
        if store is not None:
            write_points_trajectory(store, ep.traj_id, {"setting": ep.setting, "split": ep.split, "start": start},
                                    frames)  # fmt: skip
        if i == 0:
            first = frames
    horizon = max((ep.length for ep in episodes), default=1) - 1
    summary, mean_curves = summarise_curves(per, ("nerfdy",), horizon, ids)
    summary["trajectories"] = len(episodes)
    return summary, mean_curves, first
