"""Stage train_perception@<scene>: train the pixelNeRF-style perception module on the
training trajectories of Env1-Env4 (one model per scene type), resuming from its
checkpoint, then measure held-out-view MSE and SSIM on the test (InD) and Extrapolate
(OoD) trajectories."""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

from intphys.cli import interrupt_on_sigterm, load_or_exit, open_input_or_exit, setup_logging, write_json  # noqa: E402
from intphys.config import SCENES  # noqa: E402
from intphys.io.stores import store_digest  # noqa: E402
from intphys.perception.data import FrameSource, split_trajectories, train_val_frames  # noqa: E402
from intphys.perception.evaluate import eval_refs, evaluate_split, mean_images, write_grid  # noqa: E402
from intphys.perception.live import TrainingLog  # noqa: E402
from intphys.perception.train import Trainer, TrainingError  # noqa: E402
from intphys.render.store import open_render, read_cameras  # noqa: E402
from intphys.runtime import torch_device, tune_allocator  # noqa: E402

log = logging.getLogger("train_perception")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scene", required=True, choices=SCENES)
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--render", required=True, help="data/render/<Scene>.zarr")
    ap.add_argument("--checkpoint", required=True, help="models/perception/<Scene>.pt (persisted; resumed)")
    ap.add_argument("--metrics", required=True, help="metrics JSON")
    ap.add_argument("--plots", required=True, help="folder for the reconstruction PNG")
    ap.add_argument("--live", required=True, help="dvclive folder of the training curves")
    args = ap.parse_args(argv)
    setup_logging()
    p = load_or_exit(args.params)
    root = open_input_or_exit(open_render, args.render, args.scene, p.scale, "render")
    if root.attrs["views"] != p.render.views:
        log.error("%s: %d views, but render.views is %d; rerun render", args.render, root.attrs["views"],
                  p.render.views)  # fmt: skip
        raise SystemExit(2)
    pp = p.perception
    if pp.device == "cuda" and not torch.cuda.is_available():
        log.error("perception.device: cuda, but torch sees no CUDA device")
        raise SystemExit(2)
    device = torch_device(pp.device)
    log.info("%s: training on %s", args.scene, device)
    torch.set_num_threads(pp.threads)
    tune_allocator(mmap=False)  # the activations' page faults (intphys/runtime.py); results unchanged
    interrupt_on_sigterm()

    splits = split_trajectories(root)
    w2c, K = (torch.from_numpy(a) for a in read_cameras(root))
    train_src = FrameSource(root, splits["train"])
    train_frames, val_frames = train_val_frames(splits["train"], train_src.frames, pp.val_frame_stride)
    ckpt = Path(args.checkpoint)
    live = Path(args.live)
    trainer = Trainer(p, args.scene, train_src, train_frames, val_frames, w2c, K, ckpt, device=device,
                      data={"render": store_digest(args.render)})
    try:
        resumed = trainer.resume()
    except TrainingError as e:
        log.error("%s", e)
        raise SystemExit(2) from None
    if not resumed and live.exists():
        shutil.rmtree(live)  # curves of a run that is not being continued
    size = pp.sizes[p.scale]
    curves = TrainingLog(live, trainer.step)
    trainer.on_log = curves.log
    log.info("%s: %d training frames from %d trajectories, %d validation frames; %d steps from step %d", args.scene,
             len(train_frames), len(splits["train"]), len(val_frames), size.steps, trainer.step)  # fmt: skip
    start = time.perf_counter()
    bar = tqdm(total=size.steps, initial=trainer.step, desc=f"perception {args.scene}", unit="step", disable=None)
    try:
        trainer.run(progress=lambda _step: bar.update())
    except TrainingError as e:
        log.error("%s", e)
        raise SystemExit(1) from None
    finally:
        bar.close()
        curves.close()
    log.info("%s: trained in %.1f s", args.scene, time.perf_counter() - start)

    mean_img = mean_images(train_src, train_frames)
    bounds = torch.tensor(pp.bounds[args.scene], dtype=torch.float32)
    metrics, grid = {}, []
    for name, split in (("ind", "test"), ("ood", "extrapolate")):
        if not splits[split]:
            continue
        src = FrameSource(root, splits[split])
        refs = eval_refs(src, size.eval_frames_per_trajectory)
        m, pairs = evaluate_split(trainer.model, src, refs, mean_img, w2c, K, list(pp.input_views), bounds,
                                  size.samples_per_ray, size.fine_samples_per_ray)  # fmt: skip
        metrics[name] = m
        grid += [(name, truth, pred) for truth, pred in pairs[:2]]
        log.info("%s %s: MSE %.1f (mean image %.1f), SSIM %.3f (mean image %.3f)", args.scene, name, m["mse"],
                 m["mean_image_mse"], m["ssim"], m["mean_image_ssim"])  # fmt: skip
    metrics["train"] = {"steps": trainer.step, "best_val_rgb_mse": trainer.best_val,
                        "input_views": list(pp.input_views)}  # fmt: skip
    write_grid(Path(args.plots) / "reconstruction.png", grid)
    write_json(args.metrics, metrics)


if __name__ == "__main__":
    main()
