"""Perception training speed: training rays per second, and the achieved GFLOP/s of the
radiance field's MLP against this machine's float32 matrix-multiply rate.

- matmul: the best of repeated (4096 x 512) @ (512 x 512) float32 products;
- MLP: forward + backward of the fully connected ResNet alone (lin_in, the per-view
  blocks with their feature inputs, the view pooling, the pooled blocks, the head) on
  the points of one training step, FLOPs counted as 2 per multiply-add, backward twice
  the forward;
- a whole training step (encoder, projection and sampling, MLP, compositing, losses,
  backward, Adam) on a synthetic batch, as rays per second.

The matmul rate of this shared machine drifts by half within minutes, so the two are
measured in alternating rounds and the fraction is the median of the rounds' ratios
(each round: the best of 3 bursts of products, then the best of 2 MLP passes), with its
range. The allocator is tuned as the training stage tunes it (``--default-allocator``:
glibc's defaults).

With ``--compute-dtype float32 bfloat16``, both precisions in the same rounds (the
fraction is still of the float32 product rate: what the machine gives the stage).

    python benchmarks/bench_perception.py [--scale default] [--threads 2] [--rounds 9] [--repeat 5]
                                          [--compute-dtype float32 bfloat16]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from intphys.config import load_params  # noqa: E402
from intphys.perception.data import Batch  # noqa: E402
from intphys.perception.model import N_LABELS, build_model, positional_encoding  # noqa: E402
from intphys.perception.train import batch_loss  # noqa: E402
from intphys.render.cameras import camera_rig  # noqa: E402
from intphys.runtime import tune_allocator  # noqa: E402


def matmul_gflops(repeat: int, dtype: torch.dtype = torch.float32) -> float:
    """Best GFLOP/s of (4096 x 512) @ (512 x 512) products in ``dtype`` (2 FLOPs per
    multiply-add; the MLP's shape) over ``repeat`` bursts of 10."""
    a, b = torch.randn(4096, 512, dtype=dtype), torch.randn(512, 512, dtype=dtype)
    best = 0.0
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(10):
            a @ b
        best = max(best, 10 * 2 * 4096 * 512 * 512 / (time.perf_counter() - t0) / 1e9)
    return best


def mlp_flops(model, points: int, views: int) -> float:
    """Forward FLOPs of the MLP for ``points`` points seen from ``views`` views."""
    w, cb, nb = model.width, model.combine_block, len(model.blocks)
    d_in = model.lin_in.in_features
    per_block = 2 * 2 * w * w
    return points * (2 * d_in * w + views * cb * (per_block + w) + (nb - cb) * per_block + 2 * w * (4 + N_LABELS))


def time_mlp(model, points: int, views: int, repeat: int) -> float:
    """Best seconds of forward + backward of the MLP part alone, in the model's compute
    precision (the sampled features in it, as ``encode`` leaves them)."""
    x = torch.randn(1, points, 3)
    z = torch.randn(1, views, points, model.combine_block * model.width).to(model.compute_dtype)
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        with model.autocast():
            h = model.lin_in(positional_encoding(x, model.pe_frequencies, model.pe_scale))[:, None]
            for i, block in enumerate(model.blocks):
                if i == model.combine_block:
                    h = h.mean(1)
                if i < model.combine_block:
                    h = h + z[..., i * model.width : (i + 1) * model.width]
                h = block(h)
            if model.combine_block == len(model.blocks):
                h = h.mean(1)
            out = model.head(torch.relu(h)).float()
        out.sum().backward()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scale", default="default")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=9, help="alternating rounds of products and MLP passes")
    ap.add_argument("--repeat", type=int, default=5, help="timed training steps")
    ap.add_argument("--default-allocator", action="store_true", help="leave glibc's malloc settings alone")
    ap.add_argument("--compute-dtype", nargs="+", choices=["float32", "bfloat16"], default=None,
                    help="the model's compute precision(s), measured in the same rounds (default: the params')")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    tuned = not args.default_allocator and tune_allocator(mmap=False)  # as stages/train_perception.py
    p = load_params(Path(__file__).resolve().parents[1] / "params.yaml")
    p = dataclasses.replace(p, scale=args.scale)
    size, per = p.perception.sizes[args.scale], p.perception
    image = p.render.image_size[args.scale]
    dtypes = args.compute_dtype or [size.compute_dtype]
    models = {}
    for dt in dtypes:
        torch.manual_seed(0)
        models[dt] = build_model(dataclasses.replace(size, compute_dtype=dt), per, "FluidCubeShake")
    views = len(per.input_views)
    points = size.batch_frames * size.rays_per_frame * size.samples_per_ray
    flops = 3 * mlp_flops(models[dtypes[0]], points, views)
    for model in models.values():
        time_mlp(model, points, views, 1)  # warm-up
    peaks, rates = [], {dt: [] for dt in dtypes}
    for _ in range(args.rounds):
        peaks.append(matmul_gflops(3))
        for dt, model in models.items():
            rates[dt].append(flops / time_mlp(model, points, views, 2) / 1e9)

    w2c, K = (torch.from_numpy(a) for a in camera_rig(p.render.cameras["FluidCubeShake"], p.render.views, image))
    rng = np.random.default_rng(0)
    targets = [v for v in range(p.render.views) if v not in per.input_views]
    b, r = size.batch_frames, size.rays_per_frame
    batch = Batch(
        images=torch.rand(b, views, 3, image, image),
        masks=torch.from_numpy(rng.choice([0, 1, 3, 10], (b, views, image, image))),
        pixels=torch.from_numpy(rng.integers(0, image, (b, r, 2))),
        views=torch.from_numpy(rng.choice(targets, (b, r))),
        rgb=torch.rand(b, r, 3),
        labels=torch.from_numpy(rng.choice([0, 1, 3, 10], (b, r))),
    )
    bounds = torch.tensor(per.bounds["FluidCubeShake"])
    opts = {dt: torch.optim.Adam(m.parameters(), lr=1e-4) for dt, m in models.items()}
    gen = torch.Generator().manual_seed(0)
    steps = {dt: [] for dt in dtypes}
    for r_ in range(args.repeat + 1):
        for dt, model in models.items():  # interleaved, so that a slow spell hits every precision alike
            t0 = time.perf_counter()
            loss = batch_loss(model, batch, w2c, K, list(per.input_views), bounds, size.samples_per_ray,
                              per.label_loss_weight, gen, size.fine_samples_per_ray)["total"]  # fmt: skip
            opts[dt].zero_grad()
            loss.backward()
            opts[dt].step()
            if r_ > 0:  # the first: warm-up
                steps[dt].append(time.perf_counter() - t0)
    report = {
        "scale": args.scale,
        "threads": args.threads,
        "allocator": "tuned" if tuned else "glibc defaults",
        "model": {"width": size.width, "blocks": size.blocks, "combine_block": size.combine_block,
                  "input_views": views, "image": image},  # fmt: skip
        "points_per_step": points,
        "rounds": args.rounds,
        "matmul_gflops_median": round(statistics.median(peaks), 1),
        "matmul_gflops_range": [round(min(peaks), 1), round(max(peaks), 1)],
    }
    for dt in dtypes:
        ratios = [r / q for r, q in zip(rates[dt], peaks, strict=True)]
        step_s = statistics.median(steps[dt])
        report[dt] = {
            "mlp_gflops_median": round(statistics.median(rates[dt]), 1),
            "mlp_fraction_of_float32_matmul": round(statistics.median(ratios), 3),
            "mlp_fraction_range": [round(min(ratios), 3), round(max(ratios), 3)],
            "train_step_s": round(step_s, 3),
            "train_rays_per_s": round(b * r / step_s, 1),
        }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
