"""Stage render@<scene>: six-view RGB videos, colour-prior masks and true segmentation
of every simulated trajectory into data/render/<Scene>.zarr, with previews and mask IoU."""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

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
from intphys.io.sim import open_sim, read_trajectory, trajectory_ids  # noqa: E402
from intphys.io.stores import atomic_store  # noqa: E402
from intphys.render.run import (  # noqa: E402
    iou_summary,
    make_renderer,
    mask_counts,
    render_trajectory,
    scene_cameras,
    set_rasteriser_threads,
    trajectory_labels,
    write_mask_grid,
    write_mosaic_gif,
)
from intphys.render.store import write_cameras, write_render_trajectory  # noqa: E402

log = logging.getLogger("render")

_worker: dict = {}


def _init_worker(p: Params, scene: str, sim_path: str) -> None:
    set_rasteriser_threads(p.render.threads_per_worker)
    _worker.update(params=p, scene=scene, sim=open_sim(sim_path, scene), renderer=make_renderer(p, scene))


def _render_one(traj_id: str):
    traj = read_trajectory(_worker["sim"], traj_id)
    images = render_trajectory(_worker["params"], _worker["scene"], traj, _worker["renderer"])
    return traj["attrs"], images, mask_counts(images, trajectory_labels(traj))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scene", required=True, choices=SCENES)
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--sim", required=True, help="data/sim/<Scene>.zarr")
    ap.add_argument("--out", required=True, help="data/render/<Scene>.zarr")
    ap.add_argument("--metrics", required=True, help="metrics JSON")
    ap.add_argument("--plots", required=True, help="folder for the preview GIF and PNG")
    args = ap.parse_args(argv)
    setup_logging()
    p = load_or_exit(args.params, precisions=False)  # no torch here: its import would cost 3 s
    sim = open_input_or_exit(open_sim, args.sim, args.scene, p.scale, "simulate")
    ids = trajectory_ids(sim)
    if p.render.preview.trajectory >= len(ids):
        log.error("render.preview.trajectory: %d, but %s holds %d trajectories", p.render.preview.trajectory,
                  args.sim, len(ids))  # fmt: skip
        raise SystemExit(2)
    interrupt_on_sigterm()
    w2c, K, size = scene_cameras(p, args.scene)
    workers = min(p.render.workers, len(ids))
    log.info("%s: %d trajectories, %d views at %d px, %d workers", args.scene, len(ids), len(w2c), size, workers)
    start = time.perf_counter()
    preview_id = ids[p.render.preview.trajectory]
    counts: dict[str, dict[int, list[int]]] = {}
    attrs = {"width": size, "height": size, "views": len(w2c), "scale": p.scale, "dt": sim.attrs["dt"]}
    with atomic_store(args.out, args.scene, attrs) as root:
        write_cameras(root, w2c, K)
        root.create_group("trajectories")
        bar = tqdm(total=len(ids), desc=f"render {args.scene}", unit="traj", disable=None)
        with bar, ordered_pool(workers, _init_worker, (p, args.scene, args.sim), _render_one, ids) as results:
            for traj_id, (tattrs, images, c) in zip(ids, results, strict=True):
                write_render_trajectory(root, traj_id, {"setting": tattrs["setting"], "split": tattrs["split"]}, images)
                split = counts.setdefault(tattrs["split"], {})
                for label, (i, u) in c.items():
                    acc = split.setdefault(label, [0, 0])
                    acc[0] += i
                    acc[1] += u
                if traj_id == preview_id:
                    preview = images
                bar.update()
    plots = Path(args.plots)
    write_mosaic_gif(plots / "mosaic.gif", preview["rgb"], p.render.preview.gif_fps)
    write_mask_grid(plots / "masks.png", preview, p.render.preview.frames)
    frames = len(ids) * int(sim.attrs["frames"])
    write_json(args.metrics, {"iou": iou_summary(counts), "trajectories": len(ids), "images": frames * len(w2c)})
    log.info("%s: done in %.1f s -> %s", args.scene, time.perf_counter() - start, args.out)


if __name__ == "__main__":
    main()
