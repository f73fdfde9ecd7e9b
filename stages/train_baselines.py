"""Stage train_baselines@<scene>: train NeRF-dy and the GQN-like autoencoder on the
training trajectories of Env1-Env4 (the same frames, views and masks as the perception
module), each resuming from its checkpoint; then measure held-out-view MSE and SSIM on
the test (InD) and Extrapolate (OoD) trajectories, and roll NeRF-dy's latent out
open-loop over every test trajectory, decoded to points on the extraction grid."""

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

from intphys.baselines.evaluate import evaluate_ae_split, evaluate_rollouts  # noqa: E402
from intphys.baselines.train import MODELS, Trainer, read_actions  # noqa: E402
from intphys.cli import interrupt_on_sigterm, load_or_exit, open_input_or_exit, setup_logging, write_json  # noqa: E402
from intphys.config import SCENES  # noqa: E402
from intphys.dynamics.data import load_episodes  # noqa: E402
from intphys.dynamics.evaluate import write_curves_csv  # noqa: E402
from intphys.io.sim import open_sim, trajectory_ids  # noqa: E402
from intphys.io.stores import atomic_store, store_digest  # noqa: E402
from intphys.perception.data import FrameSource, split_trajectories, train_val_frames  # noqa: E402
from intphys.perception.evaluate import eval_refs, evaluate_split, mean_images, write_grid  # noqa: E402
from intphys.perception.live import TrainingLog  # noqa: E402
from intphys.perception.train import TrainingError  # noqa: E402
from intphys.points.run import extract_settings  # noqa: E402
from intphys.points.store import open_points  # noqa: E402
from intphys.render.store import open_render, read_cameras  # noqa: E402
from intphys.runtime import torch_device  # noqa: E402

log = logging.getLogger("train_baselines")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scene", required=True, choices=SCENES)
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--render", required=True, help="data/render/<Scene>.zarr")
    ap.add_argument("--sim", required=True, help="data/sim/<Scene>.zarr (the shapes' poses: the actions)")
    ap.add_argument("--points", required=True, help="data/points/<Scene>.zarr (the rollouts' start and targets)")
    ap.add_argument("--checkpoints", required=True, help="folder of <model>.pt (persisted; resumed)")
    ap.add_argument("--rollouts", required=True, help="NeRF-dy's decoded rollouts, a points store")
    ap.add_argument("--metrics", required=True, help="metrics JSON")
    ap.add_argument("--plots", required=True, help="folder for the curves and the reconstruction PNG")
    ap.add_argument("--live", required=True, help="folder of the dvclive curves, one per model")
    args = ap.parse_args(argv)
    setup_logging()
    p = load_or_exit(args.params)
    render = open_input_or_exit(open_render, args.render, args.scene, p.scale, "render")
    sim = open_input_or_exit(open_sim, args.sim, args.scene, p.scale, "simulate")
    points = open_input_or_exit(open_points, args.points, args.scene, p.scale, "extract_points")
    ids = trajectory_ids(sim)
    if sorted(render["trajectories"].group_keys()) != ids or sorted(points["trajectories"].group_keys()) != ids:
        log.error("%s, %s and %s hold different trajectories; rerun render and extract_points", args.render,
                  args.points, args.sim)  # fmt: skip
        raise SystemExit(2)
    bp, pp = p.baselines, p.perception
    if bp.device == "cuda" and not torch.cuda.is_available():
        log.error("baselines.device: cuda, but torch sees no CUDA device")
        raise SystemExit(2)
    device = torch_device(bp.device)
    torch.set_num_threads(bp.threads)
    interrupt_on_sigterm()

    splits = split_trajectories(render)
    w2c, K = (torch.from_numpy(a) for a in read_cameras(render))
    train_src = FrameSource(render, splits["train"])
    train_frames, val_frames = train_val_frames(splits["train"], train_src.frames, pp.val_frame_stride)
    actions = read_actions(sim, ids)
    input_views = list(pp.input_views)
    targets = [v for v in range(train_src.views) if v not in input_views]
    bounds = torch.tensor(pp.bounds[args.scene], dtype=torch.float32)
    mean_img = mean_images(train_src, train_frames)
    eval_per_traj = pp.sizes[p.scale].eval_frames_per_trajectory
    st = extract_settings(p, args.scene)
    samples = bp.sizes[p.scale].samples_per_ray
    metrics: dict = {}
    grid = []
    data = {"render": store_digest(args.render), "sim": store_digest(args.sim)}
    for name in MODELS:
        ckpt, live = Path(args.checkpoints) / f"{name}.pt", Path(args.live) / name
        trainer = Trainer(p, args.scene, name, train_src, train_frames, val_frames,
                          {t: actions[t] for t in splits["train"]}, w2c, K, ckpt, device=device, data=data)  # fmt: skip
        try:
            resumed = trainer.resume()
        except TrainingError as e:
            log.error("%s", e)
            raise SystemExit(2) from None
        if not resumed and live.exists():
            shutil.rmtree(live)
        curves_log = TrainingLog(live, trainer.step)
        trainer.on_log = curves_log.log
        start = time.perf_counter()
        bar = tqdm(total=trainer.total_steps, initial=trainer.step, desc=f"{name} {args.scene}", unit="step",
                   disable=None)  # fmt: skip
        try:
            trainer.run(progress=lambda _s, b=bar: b.update())
        except TrainingError as e:
            log.error("%s", e)
            raise SystemExit(1) from None
        finally:
            bar.close()
            curves_log.close()
        train_s = time.perf_counter() - start
        model = trainer.model.cpu().eval()
        m: dict = {"train": {"steps": trainer.step, "best_val_rgb_mse": trainer.best_val,
                             "best_val_latent_mse": trainer.best_dyn_val, "run_seconds": round(train_s, 1),
                             "seconds": None if trainer.seconds is None else round(trainer.seconds, 1)}}  # fmt: skip
        start = time.perf_counter()
        for split_name, split in (("ind", "test"), ("ood", "extrapolate")):
            if not splits[split]:
                continue
            src = FrameSource(render, splits[split])
            refs = eval_refs(src, eval_per_traj)
            if name == "nerfdy":
                r, pairs = evaluate_split(model, src, refs, mean_img, w2c, K, input_views, bounds, samples)
            else:
                r, pairs = evaluate_ae_split(model, src, refs, mean_img, targets)
            m[split_name] = r
            grid.append((f"{name} {split_name}", *pairs[0]))
            log.info("%s %s %s: MSE %.1f, SSIM %.3f", args.scene, name, split_name, r["mse"], r["ssim"])
        metrics[name] = m
        if name == "nerfdy":
            with atomic_store(args.rollouts, args.scene, {"scale": p.scale, "model": "nerfdy"}) as store:
                store.create_group("trajectories")
                for split_name, split in (("ind", "test"), ("ood", "extrapolate")):
                    eps = load_episodes(points, sim, splits[split], truth=True)
                    summary, mean_curves, _ = evaluate_rollouts(model, eps, render, actions, w2c.numpy(), K.numpy(),
                                                                st, store)  # fmt: skip
                    m[split_name]["rollout"] = summary
                    write_curves_csv(Path(args.plots) / f"chamfer_{split_name}.csv", mean_curves)
                    log.info("%s nerfdy %s: rollout Chamfer to the particles %s", args.scene, split_name,
                             summary["nerfdy"]["truth"]["chamfer_mean"])  # fmt: skip
        m["eval_seconds"] = round(time.perf_counter() - start, 1)
    write_grid(Path(args.plots) / "reconstruction.png", grid)
    write_json(args.metrics, metrics)


if __name__ == "__main__":
    main()
