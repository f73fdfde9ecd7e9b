"""Stage train_dynamics@<scene>: train the graph dynamics module on the extracted points
of the training trajectories (no correspondence: Chamfer plus spacing loss on two-step
rollouts), resuming from its checkpoint; then roll it out open-loop over every test (InD)
and Extrapolate (OoD) trajectory beside the trivial predictors, and write the Chamfer
curves, the rollouts' store and a GIF."""

from __future__ import annotations

import argparse
import dataclasses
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
from intphys.dynamics.data import load_episodes, split_trajectories, tracked_particles  # noqa: E402
from intphys.dynamics.evaluate import evaluate_split, write_curves_csv, write_rollout_gif  # noqa: E402
from intphys.dynamics.train import Trainer, TrainingError, step_settings  # noqa: E402
from intphys.io.sim import open_sim, trajectory_ids  # noqa: E402
from intphys.io.stores import atomic_store, store_digest  # noqa: E402
from intphys.perception.live import TrainingLog  # noqa: E402
from intphys.points.store import open_points  # noqa: E402
from intphys.render.store import open_render, read_cameras  # noqa: E402
from intphys.runtime import torch_device, tune_allocator  # noqa: E402

log = logging.getLogger("train_dynamics")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scene", required=True, choices=SCENES)
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--points", required=True, help="data/points/<Scene>.zarr")
    ap.add_argument("--sim", required=True, help="data/sim/<Scene>.zarr (shapes; particles for the metrics)")
    ap.add_argument("--render", required=True, help="data/render/<Scene>.zarr (the GIF's camera)")
    ap.add_argument("--checkpoint", required=True, help="models/dynamics/<Scene>.pt (persisted; resumed)")
    ap.add_argument("--rollouts", required=True, help="data/rollouts/<Scene>.zarr")
    ap.add_argument("--metrics", required=True, help="metrics JSON")
    ap.add_argument("--plots", required=True, help="folder for the curves and the GIF")
    ap.add_argument("--live", required=True, help="dvclive folder of the training curves")
    ap.add_argument("--ablation", choices=["no_spacing"], help="no_spacing: train without the spacing loss "
                    "(sigma = 0), the paper's ablation; other outputs, same params")  # fmt: skip
    ap.add_argument("--supervision", choices=["points", "particles"], help="instead of dynamics.supervision: "
                    "particles trains the correspondence upper bound (DPI-Net's setting); other outputs, same params "
                    "otherwise")  # fmt: skip
    args = ap.parse_args(argv)
    setup_logging()
    p = load_or_exit(args.params)
    if args.supervision is not None:
        p = dataclasses.replace(p, dynamics=dataclasses.replace(p.dynamics, supervision=args.supervision))
    points = open_input_or_exit(open_points, args.points, args.scene, p.scale, "extract_points")
    sim = open_input_or_exit(open_sim, args.sim, args.scene, p.scale, "simulate")
    render = open_input_or_exit(open_render, args.render, args.scene, p.scale, "render")
    ids = trajectory_ids(sim)
    if sorted(points["trajectories"].group_keys()) != ids:
        log.error("%s and %s hold different trajectories; rerun extract_points", args.points, args.sim)
        raise SystemExit(2)
    dp = p.dynamics
    if dp.device == "cuda" and not torch.cuda.is_available():
        log.error("dynamics.device: cuda, but torch sees no CUDA device")
        raise SystemExit(2)
    device = torch_device(dp.device)
    torch.set_num_threads(dp.threads)
    tune_allocator()  # the per-edge tensors' page faults (intphys/runtime.py)
    k = dp.sizes[p.scale].val_trajectories_per_setting
    train_ids, val_ids, tests = split_trajectories(sim, k)
    if dp.preview.trajectory >= len(tests["ind"]):
        log.error("dynamics.preview.trajectory: %d, but %s holds %d test trajectories", dp.preview.trajectory,
                  args.sim, len(tests["ind"]))  # fmt: skip
        raise SystemExit(2)
    if not train_ids:
        log.error("dynamics.sizes.%s.val_trajectories_per_setting: %d leaves a setting without training trajectories",
                  p.scale, k)  # fmt: skip
        raise SystemExit(2)
    if not val_ids:
        log.info("%s: no trajectory held out; validating on training windows", args.scene)
        val_ids = train_ids
    interrupt_on_sigterm()

    particles = dp.supervision == "particles"
    train = load_episodes(points, sim, train_ids, truth=particles)
    val = load_episodes(points, sim, val_ids, truth=particles)
    if particles:
        train = [tracked_particles(e, p.points.min_points) for e in train]
        val = [tracked_particles(e, p.points.min_points) for e in val]
    ckpt, live = Path(args.checkpoint), Path(args.live)
    try:
        spacing_weight = 0.0 if args.ablation == "no_spacing" else None
        data = {"points": store_digest(args.points), "sim": store_digest(args.sim)}
        trainer = Trainer(p, args.scene, train, val, ckpt, spacing_weight=spacing_weight, device=device, data=data)
        resumed = trainer.resume()
    except TrainingError as e:
        log.error("%s", e)
        raise SystemExit(2) from None
    if not resumed and live.exists():
        shutil.rmtree(live)
    curves_log = TrainingLog(live, trainer.step)
    trainer.on_log = curves_log.log
    log.info("%s: %d training windows from %d trajectories (%d for validation); %d steps from step %d, on %s",
             args.scene, len(trainer.windows), len(train), len(val), trainer.total_steps, trainer.step,
             device)  # fmt: skip
    start = time.perf_counter()
    bar = tqdm(total=trainer.total_steps, initial=trainer.step, desc=f"dynamics {args.scene}", unit="step",
               disable=None)  # fmt: skip
    try:
        trainer.run(progress=lambda _s: bar.update())
    except TrainingError as e:
        log.error("%s", e)
        raise SystemExit(1) from None
    finally:
        bar.close()
        curves_log.close()
    train_s = time.perf_counter() - start
    log.info("%s: trained in %.1f s", args.scene, train_s)

    model = trainer.model.cpu().eval()
    st = step_settings(p, args.scene, spacing_weight)  # the rollouts' steps, frame-averaged by params
    metrics: dict = {}
    plots = Path(args.plots)
    start = time.perf_counter()
    with atomic_store(args.rollouts, args.scene, {"scale": p.scale, "supervision": dp.supervision}) as store:
        store.create_group("trajectories")
        for name, tids in tests.items():
            eps = load_episodes(points, sim, tids, truth=True)
            if particles:
                eps = [tracked_particles(e, p.points.min_points) for e in eps]
            if name == "ind":  # the GIF's trajectory first
                i = dp.preview.trajectory
                eps = [eps[i], *eps[:i], *eps[i + 1:]]
            summary, mean_curves, first = evaluate_split(model, eps, st, store)
            metrics[name] = summary
            write_curves_csv(plots / f"chamfer_{name}.csv", mean_curves)
            if name == "ind":
                w2c, K = read_cameras(render)
                write_rollout_gif(plots / "rollout.gif", eps[0], first, w2c[0], K[0], render.attrs["width"],
                                  dp.preview.gif_fps)  # fmt: skip
            for pred, v in summary.items():
                if isinstance(v, dict):
                    log.info("%s %s %s: Chamfer to the particles %s, to the extracted points %s", args.scene, name,
                             pred, v.get("truth", {}).get("chamfer_mean"), v["extracted"]["chamfer_mean"])  # fmt: skip
    metrics["train"] = {"steps": trainer.step, "best_val_chamfer": trainer.best_val, "windows": len(trainer.windows),
                        "supervision": dp.supervision}  # fmt: skip
    metrics["rollout"] = {"frame_average": st.turns, "dtype": st.dtype, "base_motion": st.base_motion}
    log.info("%s: evaluated in %.1f s", args.scene, time.perf_counter() - start)
    write_json(args.metrics, metrics)


if __name__ == "__main__":
    main()
