"""Stage simulate@<scene>: Taichi trajectories of one scene into data/sim/<Scene>.zarr."""

from __future__ import annotations

import argparse
import logging
import multiprocessing as mp
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tqdm import tqdm  # noqa: E402

from intphys.cli import interrupt_on_sigterm, load_or_exit, setup_logging, write_json  # noqa: E402
from intphys.config import SCENES, Params  # noqa: E402
from intphys.io.stores import atomic_store  # noqa: E402
from intphys.sim.metrics import trajectory_metrics  # noqa: E402
from intphys.sim.run import init_taichi, make_solver, plan_trajectories, simulate_trajectory  # noqa: E402
from intphys.sim.store import write_trajectory  # noqa: E402

log = logging.getLogger("simulate")

_worker: dict = {}


def _init_worker(p: Params, scene: str) -> None:
    init_taichi(p.simulate.arch, p.simulate.threads_per_worker)
    _worker.update(params=p, scene=scene, solver=make_solver(p, scene))


def _run_one(job: tuple[int, str, str]):
    traj_id, setting, _split = job
    return simulate_trajectory(_worker["params"], _worker["scene"], setting, traj_id, _worker["solver"])


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scene", required=True, choices=SCENES)
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--out", required=True, help="data/sim/<Scene>.zarr")
    ap.add_argument("--metrics", required=True, help="metrics JSON")
    args = ap.parse_args(argv)
    setup_logging()
    p = load_or_exit(args.params, precisions=False)  # no torch here: its import would cost 3 s
    interrupt_on_sigterm()
    jobs = plan_trajectories(p, args.scene)
    sp = p.scale_params
    log.info(
        "%s: %d trajectories x %d frames at scale %s, %d workers",
        args.scene,
        len(jobs),
        sp.frames_per_trajectory,
        p.scale,
        p.simulate.workers,
    )
    start = time.perf_counter()
    per_traj = {}
    attrs = {"dt": sp.frame_dt_s, "scale": p.scale, "seed": p.seed, "frames": sp.frames_per_trajectory}
    with atomic_store(args.out, args.scene, attrs) as root:
        root.create_group("trajectories")
        bar = tqdm(total=len(jobs), desc=f"simulate {args.scene}", unit="traj", disable=None)
        if p.simulate.workers == 1:
            _init_worker(p, args.scene)
            results = map(_run_one, jobs)
            pool = None
        else:
            pool = mp.get_context("spawn").Pool(min(p.simulate.workers, len(jobs)), _init_worker, (p, args.scene))
            results = pool.imap(_run_one, jobs)  # ordered: the store's bytes do not depend on timing
        try:
            for (traj_id, setting, split), traj in zip(jobs, results, strict=False):
                write_trajectory(root, traj_id, traj, setting, split)
                per_traj[f"{traj_id:06d}"] = trajectory_metrics(traj.as_record(), p.simulate.wall_thickness)
                bar.update()
        finally:
            bar.close()
            if pool is not None:
                pool.terminate()
                pool.join()
    worst = {
        "trajectories": len(jobs),
        "train": sum(j[2] == "train" for j in jobs),
        "test": sum(j[2] == "test" for j in jobs),
        "extrapolate": sum(j[2] == "extrapolate" for j in jobs),
        "non_finite": sum(m["non_finite"] for m in per_traj.values()),
        "max_particles_in_walls": max(m["max_particles_in_walls"] for m in per_traj.values()),
        "min_height_over_radius": min(m["min_height_over_radius"] for m in per_traj.values()),
    }
    for key in ("max_rigidity_error",):
        vals = [m[key] for m in per_traj.values() if key in m]
        if vals:
            worst[key] = max(vals)
    for key in ("fluid_in_container_final", "granular_mean_displacement"):
        vals = [m[key] for m in per_traj.values() if key in m]
        if vals:
            worst[f"mean_{key}"] = sum(vals) / len(vals)
    write_json(args.metrics, {"summary": worst, "trajectories": per_traj})
    log.info("%s: done in %.1f s -> %s", args.scene, time.perf_counter() - start, args.out)


if __name__ == "__main__":
    main()
