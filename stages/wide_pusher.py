"""Stage wide_pusher: the paper's wider-pusher test. The first InD test trajectories of
GranularPush are simulated again (same seeds: the same piles and pushes) with the pusher
``evaluate.wide_pusher.width_scales`` times as wide, rendered, their points extracted by
the trained perception module, and rolled out open-loop by the dynamics model trained on
the normal pusher, beside the trivial predictors; Chamfer metrics, curves and a GIF per
width."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from intphys.cli import interrupt_on_sigterm, load_or_exit, open_input_or_exit, setup_logging, write_json  # noqa: E402
from intphys.config import Params  # noqa: E402
from intphys.dynamics.data import load_episodes  # noqa: E402
from intphys.dynamics.evaluate import evaluate_split, write_curves_csv, write_rollout_gif  # noqa: E402
from intphys.dynamics.train import TrainingError, load_dynamics, step_settings  # noqa: E402
from intphys.io.sim import open_sim, read_trajectory  # noqa: E402
from intphys.io.stores import atomic_store  # noqa: E402
from intphys.points.run import CheckpointError, extract_settings, extract_trajectory, load_perception  # noqa: E402
from intphys.points.store import open_points, write_points_trajectory  # noqa: E402
from intphys.render.run import make_renderer, render_trajectory, scene_cameras, set_rasteriser_threads  # noqa: E402
from intphys.render.store import open_render, write_cameras, write_render_trajectory  # noqa: E402
from intphys.runtime import tune_allocator  # noqa: E402
from intphys.sim.run import init_taichi, make_solver, plan_trajectories, simulate_trajectory  # noqa: E402
from intphys.sim.store import write_trajectory  # noqa: E402

if TYPE_CHECKING:
    import numpy as np
    import zarr

    from intphys.render.renderer import FrameRenderer

log = logging.getLogger("wide_pusher")
SCENE = "GranularPush"


def with_pusher_width(p: Params, factor: float) -> Params:
    """params with GranularPush's pusher ``factor`` times as wide."""
    sc = p.scenes.GranularPush
    wide = dataclasses.replace(sc, pusher_width_scale=sc.pusher_width_scale * factor)
    return dataclasses.replace(p, scenes=dataclasses.replace(p.scenes, GranularPush=wide))


def width_name(factor: float) -> str:
    return f"w{factor:g}"


def render_store(
    path: Path, sim: zarr.Group, ids: list[str], pw: Params, renderer: FrameRenderer, w2c: np.ndarray,
    K: np.ndarray, size: int,
) -> None:  # fmt: skip
    with atomic_store(path, SCENE, {"width": size, "height": size, "views": len(w2c), "scale": pw.scale,
                                    "dt": sim.attrs["dt"]}) as root:  # fmt: skip
        write_cameras(root, w2c, K)
        root.create_group("trajectories")
        for tid in ids:
            traj = read_trajectory(sim, tid)
            images = render_trajectory(pw, SCENE, traj, renderer)
            write_render_trajectory(root, tid, {"setting": traj["attrs"]["setting"], "split": traj["attrs"]["split"]},
                                    images)  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--render", required=True, help="data/render/GranularPush.zarr (the trained views' store)")
    ap.add_argument("--sim", required=True, help="data/sim/GranularPush.zarr (the same trajectories, normal width)")
    ap.add_argument("--points", required=True, help="data/points/GranularPush.zarr")
    ap.add_argument("--perception", required=True, help="models/perception/GranularPush.pt")
    ap.add_argument("--dynamics", required=True, help="models/dynamics/GranularPush.pt")
    ap.add_argument("--out", required=True, help="folder of the stores, one sim/render/points triple per width")
    ap.add_argument("--metrics", required=True, help="metrics JSON")
    ap.add_argument("--plots", required=True, help="folder for the curves and GIFs")
    args = ap.parse_args(argv)
    setup_logging()
    p = load_or_exit(args.params)
    render0 = open_input_or_exit(open_render, args.render, SCENE, p.scale, "render")
    width, height = render0.attrs["width"], render0.attrs["height"]
    try:
        field = load_perception(args.perception, p, SCENE, width, height)
        dyn = load_dynamics(args.dynamics, p, SCENE)
    except (CheckpointError, TrainingError, FileNotFoundError) as e:
        log.error("%s", e)
        raise SystemExit(2) from None
    wp = p.evaluate.wide_pusher
    jobs = [j for j in plan_trajectories(p, SCENE) if j[2] == "test"][: wp.trajectories[p.scale]]
    if not jobs:
        log.error("evaluate.wide_pusher: %s has no InD test trajectory at scale %s", SCENE, p.scale)
        raise SystemExit(2)
    interrupt_on_sigterm()
    torch.set_num_threads(p.points.threads_per_worker * p.points.workers)
    tune_allocator()  # the per-edge tensors' page faults (intphys/runtime.py)
    init_taichi(p.simulate.arch, p.simulate.threads_per_worker * p.simulate.workers)
    set_rasteriser_threads(p.render.threads_per_worker)
    st, ex = step_settings(p, SCENE), extract_settings(p, SCENE)
    iv = list(p.perception.input_views)
    out, plots = Path(args.out), Path(args.plots)
    # the same trajectories with the trained width, from the pipeline's own stores
    sim1 = open_input_or_exit(open_sim, args.sim, SCENE, p.scale, "simulate")
    points1 = open_input_or_exit(open_points, args.points, SCENE, p.scale, "extract_points")
    summary, mean_curves, _ = evaluate_split(dyn, load_episodes(points1, sim1, [f"{j[0]:06d}" for j in jobs],
                                                                truth=True), st)  # fmt: skip
    write_curves_csv(plots / "chamfer_w1.csv", mean_curves)
    sc = p.scenes.GranularPush
    metrics: dict = {"w1": {**summary, "pusher_width": float(sc.pusher_size_xyz[0] * sc.pusher_width_scale)}}
    for factor in wp.width_scales:
        start = time.perf_counter()
        pw, name = with_pusher_width(p, factor), width_name(factor)
        sim_path, render_path, points_path = (out / name / f"{k}.zarr" for k in ("sim", "render", "points"))
        sp = pw.scale_params
        attrs = {"dt": sp.frame_dt_s, "scale": p.scale, "seed": p.seed, "frames": sp.frames_per_trajectory,
                 "pusher_width_factor": factor}  # fmt: skip
        solver = make_solver(pw, SCENE)
        with atomic_store(sim_path, SCENE, attrs) as root:
            root.create_group("trajectories")
            for traj_id, setting, split in jobs:
                write_trajectory(root, traj_id, simulate_trajectory(pw, SCENE, setting, traj_id, solver), setting,
                                 split)  # fmt: skip
        sim = open_sim(sim_path, SCENE)
        ids = sorted(sim["trajectories"].group_keys())
        w2c, K, size = scene_cameras(pw, SCENE)
        renderer = make_renderer(pw, SCENE)
        try:
            render_store(render_path, sim, ids, pw, renderer, w2c, K, size)
        finally:
            renderer.close()
        render = open_render(render_path, SCENE)
        with atomic_store(points_path, SCENE, {"scale": p.scale, "grid": list(ex.grid.shape)}) as root:
            root.create_group("trajectories")
            for tid in ids:
                g = render[f"trajectories/{tid}"]
                frames, _ = extract_trajectory(field, g["rgb"][...], g["mask"][...], w2c, K, iv, ex)
                write_points_trajectory(root, tid, dict(g.attrs), frames)
        eps = load_episodes(open_points(points_path, SCENE), sim, ids, truth=True)
        summary, mean_curves, first = evaluate_split(dyn, eps, st)
        write_curves_csv(plots / f"chamfer_{name}.csv", mean_curves)
        write_rollout_gif(plots / f"rollout_{name}.gif", eps[0], first, w2c[0], K[0], size, p.evaluate.gif_fps)
        gp = pw.scenes.GranularPush
        summary["pusher_width"] = float(gp.pusher_size_xyz[0] * gp.pusher_width_scale)
        summary["seconds"] = round(time.perf_counter() - start, 1)
        metrics[name] = summary
        log.info("width x%g: Chamfer to the particles: model %s, static %s, follow_shape %s (%.1f s)", factor,
                 summary["model"]["truth"]["chamfer_mean"], summary["static"]["truth"]["chamfer_mean"],
                 summary["follow_shape"]["truth"]["chamfer_mean"], summary["seconds"])  # fmt: skip
    write_json(args.metrics, metrics)


if __name__ == "__main__":
    main()
