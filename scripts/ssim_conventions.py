"""The perception stage's held-out SSIM in two conventions, on the same rendered images:
the stage's (Wang et al. 2004: an 11 x 11 Gaussian window, sigma 1.5, population
covariance) and pixelNeRF's evaluation (``eval/calc_metrics.py``: scikit-image's
defaults, a 7 x 7 uniform window with sample covariance, on [0, 1] floats). The paper
does not say which it used; the stage's targets are read on the first.

    python scripts/ssim_conventions.py --scene GranularPush [--render R] [--checkpoint C]

The render store and checkpoint default to the pipeline's (data/render, models/perception);
the frames and views are the stage's evaluation's (``evaluate_split``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from skimage.metrics import structural_similarity

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from intphys.config import SCENES, load_params  # noqa: E402
from intphys.perception.data import FrameSource, split_trajectories, train_val_frames  # noqa: E402
from intphys.perception.evaluate import eval_refs, evaluate_split, mean_images, ssim  # noqa: E402
from intphys.points.run import load_perception  # noqa: E402
from intphys.render.store import open_render, read_cameras  # noqa: E402


def ssim_pixelnerf(a: np.ndarray, b: np.ndarray) -> float:
    """SSIM of two uint8 RGB images as pixelNeRF's evaluation computes it."""
    return float(structural_similarity(a.astype(np.float32) / 255, b.astype(np.float32) / 255, channel_axis=-1,
                                       data_range=1))  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--params", default=str(ROOT / "params.yaml"))
    ap.add_argument("--scene", required=True, choices=SCENES)
    ap.add_argument("--render", help="render store (default data/render/<Scene>.zarr)")
    ap.add_argument("--checkpoint", help="perception checkpoint (default models/perception/<Scene>.pt)")
    args = ap.parse_args()
    p = load_params(args.params)
    pp, size = p.perception, p.perception.sizes[p.scale]
    torch.set_num_threads(pp.threads)
    root = open_render(args.render or str(ROOT / "data" / "render" / f"{args.scene}.zarr"), args.scene)
    model = load_perception(args.checkpoint or ROOT / "models" / "perception" / f"{args.scene}.pt", p, args.scene,
                            root.attrs["width"], root.attrs["height"])  # fmt: skip
    w2c, K = (torch.from_numpy(a) for a in read_cameras(root))
    bounds = torch.tensor(pp.bounds[args.scene], dtype=torch.float32)
    splits = split_trajectories(root)
    train = FrameSource(root, splits["train"])
    mean = mean_images(train, train_val_frames(splits["train"], train.frames, pp.val_frame_stride)[0])
    for name, split in (("ind", "test"), ("ood", "extrapolate")):
        src = FrameSource(root, splits[split])
        refs = eval_refs(src, size.eval_frames_per_trajectory)
        m, pairs = evaluate_split(model, src, refs, mean, w2c, K, list(pp.input_views), bounds, size.samples_per_ray,
                                  size.fine_samples_per_ray)  # fmt: skip
        images = [(t, r) for truth, pred in pairs for t, r in zip(truth, pred, strict=True)]
        assert np.isclose(np.mean([ssim(r, t) for t, r in images]), m["ssim"])  # the stage's images and metric
        pn = np.mean([ssim_pixelnerf(r, t) for t, r in images])
        print(f"{args.scene} {name} ({len(images)} images): SSIM {m['ssim']:.3f} (the stage's), {pn:.3f} (pixelNeRF's)")


if __name__ == "__main__":
    main()
