"""Stage extract_points@<scene>: labelled point clouds of every frame of every trajectory
from the trained radiance field into data/points/<Scene>.zarr, with their distances to the
simulator's particles, point counts over time and a PNG of extracted against true points."""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

from intphys.cli import (  # noqa: E402
    interrupt_on_sigterm,
    load_or_exit,
    open_input_or_exit,
    ordered_pool,
    setup_logging,
    write_json,
)
from intphys.config import SCENES, Params  # noqa: E402
from intphys.io.sim import open_sim, trajectory_ids  # noqa: E402
from intphys.io.stores import atomic_store  # noqa: E402
from intphys.labels import CUBE0  # noqa: E402
from intphys.points.plots import write_counts_csv, write_points_png  # noqa: E402
from intphys.points.run import (  # noqa: E402
    CheckpointError,
    Distances,
    cube_stability,
    extract_settings,
    extract_trajectory,
    frame_distances,
    load_perception,
    summarise,
    true_labels,
)
from intphys.points.store import write_points_trajectory  # noqa: E402
from intphys.render.store import open_render, read_cameras  # noqa: E402

log = logging.getLogger("extract_points")

_worker: dict = {}


def _init_worker(p: Params, scene: str, render: str, sim: str, checkpoint: str) -> None:
    torch.set_num_threads(p.points.threads_per_worker)
    root = open_render(render, scene)
    w2c, K = read_cameras(root)
    model = load_perception(checkpoint, p, scene, root.attrs["width"], root.attrs["height"])
    _worker.update(p=p, scene=scene, render=root, sim=open_sim(sim, scene), model=model, w2c=w2c, K=K,
                   st=extract_settings(p, scene))  # fmt: skip


def _extract_one(traj_id: str):
    w = _worker
    g = w["render"][f"trajectories/{traj_id}"]
    masks, views = g["mask"][...], list(w["p"].perception.input_views)
    frames, stats = extract_trajectory(w["model"], g["rgb"][...], masks, w["w2c"], w["K"], views, w["st"])
    s = w["sim"][f"trajectories/{traj_id}"]
    truth = s["particles/position"][...]
    lab = true_labels(s["particles/material"][...], s["particles/instance"][...])
    dist = Distances()
    spacing = float(s.attrs["particle_spacing"])
    for f, (pts, labels) in enumerate(frames):
        frame_distances(pts, labels, truth[f], lab, spacing, dist)
    cubes = sorted(int(v) for v in np.unique(lab) if v >= CUBE0)
    return dict(g.attrs), frames, stats, dist, cube_stability(frames, cubes, masks[:, views]), truth, lab


def _merge(total: Distances, d: Distances) -> None:
    for name in ("e2t", "t2e"):
        for k, v in getattr(d, name).items():
            getattr(total, name).setdefault(k, []).extend(v)
    for name in ("missing", "frames"):
        for k, v in getattr(d, name).items():
            getattr(total, name)[k] = getattr(total, name).get(k, 0) + v


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scene", required=True, choices=SCENES)
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--render", required=True, help="data/render/<Scene>.zarr")
    ap.add_argument("--sim", required=True, help="data/sim/<Scene>.zarr (the true particles, for the metrics)")
    ap.add_argument("--checkpoint", required=True, help="models/perception/<Scene>.pt")
    ap.add_argument("--out", required=True, help="data/points/<Scene>.zarr")
    ap.add_argument("--metrics", required=True, help="metrics JSON")
    ap.add_argument("--plots", required=True, help="folder for the counts CSV and the points PNG")
    args = ap.parse_args(argv)
    setup_logging()
    p = load_or_exit(args.params)
    render = open_input_or_exit(open_render, args.render, args.scene, p.scale, "render")
    sim = open_input_or_exit(open_sim, args.sim, args.scene, p.scale, "simulate")
    ids = trajectory_ids(sim)
    if sorted(render["trajectories"].group_keys()) != ids:
        log.error("%s and %s hold different trajectories; rerun render", args.render, args.sim)
        raise SystemExit(2)
    if p.points.preview.trajectory >= len(ids):
        log.error("points.preview.trajectory: %d, but %s holds %d trajectories", p.points.preview.trajectory,
                  args.render, len(ids))  # fmt: skip
        raise SystemExit(2)
    if not Path(args.checkpoint).is_file():
        log.error("%s: no such checkpoint; run train_perception first", args.checkpoint)
        raise SystemExit(2)
    try:
        load_perception(args.checkpoint, p, args.scene, render.attrs["width"], render.attrs["height"])
    except CheckpointError as e:
        log.error("%s", e)
        raise SystemExit(2) from None
    interrupt_on_sigterm()
    st = extract_settings(p, args.scene)
    workers = min(p.points.workers, len(ids))
    log.info("%s: %d trajectories, grid %s over %s, %d workers", args.scene, len(ids), st.grid.shape,
             list(st.grid.region), workers)  # fmt: skip
    start = time.perf_counter()
    preview_id = ids[p.points.preview.trajectory]
    by_split: dict[str, Distances] = {}
    cubes: dict[str, list[dict]] = {}
    cells = {"queried": 0, "occupied": 0}
    frames_done = 0
    attrs = {"scale": p.scale, "grid": list(st.grid.shape), "region": list(st.grid.region),
             "occupancy_threshold": st.threshold, "cube_threshold": st.cube_threshold,
             "cube_labels": p.points.cube_labels, "fps_ratio": st.fps_ratio, "dt": sim.attrs["dt"]}  # fmt: skip
    if st.cube_vote_dilation:  # recorded where it acts: the stores written before the key stay as they were
        attrs["cube_vote_dilation"] = st.cube_vote_dilation
    init = (p, args.scene, args.render, args.sim, args.checkpoint)
    with atomic_store(args.out, args.scene, attrs) as root:
        root.create_group("trajectories")
        bar = tqdm(total=len(ids), desc=f"points {args.scene}", unit="traj", disable=None)
        with bar, ordered_pool(workers, _init_worker, init, _extract_one, ids) as results:
            for traj_id, (tattrs, frames, stats, dist, stab, truth, lab) in zip(ids, results, strict=True):
                write_points_trajectory(root, traj_id, {"setting": tattrs["setting"], "split": tattrs["split"]},
                                        frames)  # fmt: skip
                _merge(by_split.setdefault(tattrs["split"], Distances()), dist)
                for cube, s in stab.items():
                    cubes.setdefault(f"cube{cube - CUBE0}", []).append(s)
                for k in cells:
                    cells[k] += stats[k]
                frames_done += len(frames)
                if traj_id == preview_id:
                    preview = (frames, truth, lab)
                bar.update()
    elapsed = time.perf_counter() - start
    plots = Path(args.plots)
    write_counts_csv(plots / "counts.csv", preview[0])
    w2c, K = read_cameras(render)
    write_points_png(plots / "points.png", preview[0], preview[1], preview[2], w2c[0], K[0],
                     render.attrs["width"], p.points.preview.frames)  # fmt: skip
    metrics = {name: summarise(d) for name, d in sorted(by_split.items())}
    metrics["cubes"] = {
        name: {
            "count_cv_mean": float(np.mean([s["count_cv"] for s in v])),
            "count_cv_max": float(np.max([s["count_cv"] for s in v])),
            "min_over_median_min": float(np.min([s["min_over_median"] for s in v])),
            "max_over_median_max": float(np.max([s["max_over_median"] for s in v])),
            "frames_without_points": int(np.sum([s["frames_without_points"] for s in v])),
            "frames_without_points_while_shown": int(np.sum([s["frames_without_points_while_shown"] for s in v])),
            "trajectories": len(v),
        }
        for name, v in sorted(cubes.items())
    }
    metrics["cells"] = {"grid": int(np.prod(st.grid.shape)), "queried_per_frame": cells["queried"] / frames_done,
                        "occupied_per_frame": cells["occupied"] / frames_done}  # fmt: skip
    write_json(args.metrics, metrics)
    log.info("%s: %d frames in %.1f s (%.3f s per frame) -> %s", args.scene, frames_done, elapsed,
             elapsed / frames_done, args.out)  # fmt: skip


if __name__ == "__main__":
    main()
