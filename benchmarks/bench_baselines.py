"""Baselines training speed: one representation step of NeRF-dy (encoder, the latent
field on the rays of ``batch_frames`` frames, compositing, losses, backward, Adam) and of
the autoencoder (encoder, decoder of the target views, L2, backward, Adam) at the
params' size, on a synthetic batch, in float32 and in bfloat16 (the precision the
baselines take from ``perception.sizes.<scale>.compute_dtype``), interleaved step by step
so that both see the same machine; the median of ``--repeat`` steps each. Then a step
of the latent dynamics phase, batched against window by window (``latent_dynamics_steps``).

    python benchmarks/bench_baselines.py [--scale default] [--threads 2] [--repeat 15]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from intphys.baselines.models import AutoEncoder, NeRFDy, camera_code  # noqa: E402
from intphys.baselines.train import Trainer  # noqa: E402
from intphys.config import load_params  # noqa: E402
from intphys.perception.data import Batch  # noqa: E402
from intphys.perception.train import batch_loss  # noqa: E402
from intphys.render.cameras import camera_rig  # noqa: E402
from intphys.runtime import tune_allocator  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scale", default="default")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=15)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    tune_allocator(mmap=False)  # as the stage
    p = load_params(Path(__file__).resolve().parents[1] / "params.yaml")
    bp, size, per = p.baselines, p.baselines.sizes[args.scale], p.perception
    image = p.render.image_size[args.scale]
    views = list(per.input_views)
    targets = [v for v in range(p.render.views) if v not in views]
    w2c, K = (torch.from_numpy(a) for a in camera_rig(p.render.cameras["FluidCubeShake"], p.render.views, image))
    rng = np.random.default_rng(0)
    b, r = size.batch_frames, size.rays_per_frame
    batch = Batch(
        images=torch.rand(b, len(views), 3, image, image),
        masks=torch.from_numpy(rng.choice([0, 1, 3, 10], (b, len(views), image, image))),
        pixels=torch.from_numpy(rng.integers(0, image, (b, r, 2))),
        views=torch.from_numpy(rng.choice(targets, (b, r))),
        rgb=torch.rand(b, r, 3),
        labels=torch.from_numpy(rng.choice([0, 1, 3, 10], (b, r))),
    )
    truth = torch.rand(b, len(targets), 3, image, image)
    bounds = torch.tensor(per.bounds["FluidCubeShake"])
    common = (bp.encoder_channels, size.latent, 24, bp.dynamics_hidden, camera_code(w2c, K, image), views,
              (image, image))  # fmt: skip
    gen = torch.Generator().manual_seed(0)

    def nerfdy_step(m: NeRFDy, opt: torch.optim.Optimizer) -> None:
        loss = batch_loss(m, batch, w2c, K, views, bounds, size.samples_per_ray, per.label_loss_weight, gen)
        opt.zero_grad(set_to_none=True)
        loss["total"].backward()
        opt.step()

    def ae_step(m: AutoEncoder, opt: torch.optim.Optimizer) -> None:
        z = m.encode(batch.images, batch.masks)
        loss = torch.mean((m.decode(z, torch.tensor(targets).expand(b, -1)) - truth) ** 2)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    report: dict = {"scale": args.scale, "threads": args.threads, "batch_frames": b, "rays_per_frame": r,
                    "samples_per_ray": size.samples_per_ray}  # fmt: skip
    for name, make, step in (
        ("nerfdy", lambda dt: NeRFDy(*common, size.nerf_width, size.nerf_blocks, per.pe_frequencies, per.pe_scale, dt),
         nerfdy_step),
        ("ae", lambda dt: AutoEncoder(*common, dt), ae_step),
    ):  # fmt: skip
        models = {dt: make(getattr(torch, dt)) for dt in ("float32", "bfloat16")}
        opts = {dt: torch.optim.Adam(m.parameters(), lr=1e-4) for dt, m in models.items()}
        times: dict[str, list[float]] = {dt: [] for dt in models}
        for i in range(args.repeat + 1):
            for dt, m in models.items():
                t0 = time.perf_counter()
                step(m, opts[dt])
                if i:  # the first: warm-up
                    times[dt].append(time.perf_counter() - t0)
        med = {dt: statistics.median(v) for dt, v in times.items()}
        report[name] = {f"{dt}_step_s": round(v, 4) for dt, v in med.items()}
        report[name]["speedup"] = round(med["float32"] / med["bfloat16"], 3)
        print(f"{name}: step {med['float32'] * 1e3:.1f} ms in float32, {med['bfloat16'] * 1e3:.1f} ms in bfloat16 "
              f"({report[name]['speedup']:.2f}x)")  # fmt: skip
    report["latent_dynamics"] = latent_dynamics_steps(p, args.scale, args.repeat)
    print(json.dumps(report, indent=1))


def latent_dynamics_steps(p, scale: str, repeat: int) -> dict:
    """One step of the latent dynamics phase (the loss of a batch of multi-step rollouts,
    backward, Adam) on 24 trajectories of 60 frames of random latents and actions:
    ``Trainer.dynamics_loss`` (batched gathers) against ``dynamics_loss_naive`` (window
    by window), interleaved."""
    bp, size = p.baselines, p.baselines.sizes[scale]
    w2c, K = (torch.from_numpy(a) for a in camera_rig(p.render.cameras["FluidCubeShake"], p.render.views, 64))
    tr = Trainer.__new__(Trainer)  # the phase's state alone: no render store needed
    tr.model = AutoEncoder(bp.encoder_channels, size.latent, 24, bp.dynamics_hidden, camera_code(w2c, K, 64),
                           list(p.perception.input_views), (64, 64))  # fmt: skip
    tr.model.register_buffer("action_mean", torch.zeros(24))
    tr.model.register_buffer("action_std", torch.ones(24))
    tr.size, tr.device, tr._tables = size, "cpu", None
    rng = np.random.default_rng(1)
    trajs = [f"{i:06d}" for i in range(24)]
    tr._latents = {t: torch.from_numpy(rng.normal(size=(60, size.latent)).astype(np.float32)) for t in trajs}
    tr.actions = {t: rng.normal(size=(60, 24)).astype(np.float32) for t in trajs}
    windows = [(t, f) for t in trajs for f in range(60 - size.dynamics_rollout_steps)]
    opt = torch.optim.Adam(tr.model.dynamics.parameters(), lr=1e-4)
    times: dict[str, list[float]] = {"batched": [], "naive": []}
    for i in range(5 * repeat + 1):
        batch = [windows[j] for j in rng.choice(len(windows), size.dynamics_batch, replace=False)]
        for name, fn in (("batched", tr.dynamics_loss), ("naive", tr.dynamics_loss_naive)):
            t0 = time.perf_counter()
            loss = fn(batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if i:
                times[name].append(time.perf_counter() - t0)
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"latent dynamics: step {med['naive'] * 1e3:.2f} ms window by window, {med['batched'] * 1e3:.2f} ms "
          f"batched ({med['naive'] / med['batched']:.1f}x)")  # fmt: skip
    return {"naive_step_s": round(med["naive"], 5), "batched_step_s": round(med["batched"], 5),
            "speedup": round(med["naive"] / med["batched"], 2), "batch": size.dynamics_batch,
            "rollout_steps": size.dynamics_rollout_steps}  # fmt: skip


if __name__ == "__main__":
    main()
