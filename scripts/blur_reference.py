"""How sharp the perception targets ask a reconstruction to be: the true held-out views
of the stage's own evaluation frames (every test and Extrapolate trajectory,
``eval_frames_per_trajectory`` frames each, the views not given as inputs), blurred by a
Gaussian of sigma pixels, rounded to uint8 and scored against themselves with the stage's
MSE (0-255) and SSIM; the MSE as a ratio to the mean training image's, as the target.

    python scripts/blur_reference.py [--scenes GranularPush ...] [--sigmas 0.5 0.75 1 1.5]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy import ndimage

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from intphys.config import SCENES, load_params  # noqa: E402
from intphys.perception.data import FrameSource, split_trajectories, train_val_frames  # noqa: E402
from intphys.perception.evaluate import eval_refs, mean_images, mse_255, ssim  # noqa: E402
from intphys.render.store import open_render  # noqa: E402


def blurred(img: np.ndarray, sigma: float) -> np.ndarray:
    """(H, W, 3) uint8 blurred in the image plane only, rounded back to uint8."""
    out = ndimage.gaussian_filter(img.astype(np.float64), (sigma, sigma, 0))
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--params", default=str(ROOT / "params.yaml"))
    ap.add_argument("--scenes", nargs="+", default=list(SCENES), choices=SCENES)
    ap.add_argument("--sigmas", nargs="+", type=float, default=[0.5, 0.75, 1.0, 1.5])
    args = ap.parse_args()
    p = load_params(args.params)
    pp = p.perception
    for scene in args.scenes:
        root = open_render(str(ROOT / "data" / "render" / f"{scene}.zarr"))
        splits = split_trajectories(root)
        train = FrameSource(root, splits["train"])
        mean = mean_images(train, train_val_frames(splits["train"], train.frames, pp.val_frame_stride)[0])
        for name, split in (("ind", "test"), ("ood", "extrapolate")):
            src = FrameSource(root, splits[split])
            targets = [v for v in range(src.views) if v not in pp.input_views]
            refs = eval_refs(src, pp.sizes[p.scale].eval_frames_per_trajectory)
            rgbs = [src.get(ref)[0] for ref in refs]  # each frame read once, all its views
            truth = [rgb[v] for rgb in rgbs for v in targets]
            mean_mse = np.mean([mse_255(mean[v], rgb[v]) for rgb in rgbs for v in targets])
            cells = []
            for s in args.sigmas:
                b = [blurred(img, s) for img in truth]
                mse = np.mean([mse_255(x, y) for x, y in zip(b, truth, strict=True)])
                sim = np.mean([ssim(x, y) for x, y in zip(b, truth, strict=True)])
                cells.append(f"sigma {s}: MSE ratio {mse / mean_mse:.3f}, SSIM {sim:.3f}")
            print(f"{scene} {name} ({len(truth)} images, mean-image MSE {mean_mse:.1f}): " + "; ".join(cells))


if __name__ == "__main__":
    main()
