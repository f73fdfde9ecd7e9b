"""Simulation speed at the paper's particle counts: particle-steps per second per scene.

A particle-step is one particle advanced by one solver substep with the shipped number
of constraint iterations. Two ways of using the machine's cores are measured in the
same run: one process with N threads, and N processes of one thread (how the simulate
stage runs, one trajectory per worker). Then one whole paper-size trajectory (300
frames, plus settling) is timed per scene.

    python benchmarks/bench_sim.py [--cores 2] [--frames 30] [--full]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from intphys.config import SCENES, load_params  # noqa: E402

SETTING = "Env4"  # the largest in-distribution setting of each scene


def _params(frames: int):
    p = load_params(Path(__file__).resolve().parents[1] / "params.yaml")
    p = dataclasses.replace(p, scale="paper")
    scales = dict(p.scales)
    scales["paper"] = dataclasses.replace(scales["paper"], frames_per_trajectory=frames)
    return dataclasses.replace(p, scales=scales)


def measure(scene: str, threads: int, frames: int, profile: bool = False) -> dict:
    """Particle-steps per second of the recorded frames (settling and compilation excluded)."""
    import taichi as ti

    from intphys.sim.run import make_solver, substeps
    from intphys.sim.scenes import build_scene

    ti.init(arch=ti.cpu, cpu_max_num_threads=threads, log_level=ti.WARN, offline_cache=True, kernel_profiler=profile)
    p = _params(frames)
    rng = np.random.default_rng(0)
    sc = build_scene(p, scene, SETTING, rng)
    solver = make_solver(p, scene)
    n_sub, dt = substeps(p, sc.spacing, p.scale_params.frame_dt_s)
    ctrl = sc.controller
    solver.reset(sc.positions, sc.material, sc.instance, sc.inv_mass, sc.boxes, *ctrl.poses(0.0))
    settle = p.scenes.get(scene).settle_s
    k = 0

    def advance(n: int) -> None:
        nonlocal k
        for _ in range(n):
            t0 = k * dt
            if t0 >= ctrl.plan_time:
                ctrl.observe(t0, solver.positions())
            solver.set_shape_poses(*ctrl.poses(t0 + dt))
            solver.step(dt)
            k += 1
        ti.sync()

    advance(int(round(settle / dt)))  # settle (and compile) first: time the actual motion
    if profile:
        ti.profiler.clear_kernel_profiler_info()
    steps = frames * n_sub
    start = time.perf_counter()
    advance(steps)
    wall = time.perf_counter() - start
    if profile:
        ti.profiler.print_kernel_profiler_info("count")
    return {
        "particles": len(sc.positions),
        "substeps": steps,
        "seconds": wall,
        "particle_steps_per_s": len(sc.positions) * steps / wall,
    }


def _measure_star(args):
    return measure(*args)


def full_trajectory(scene: str, threads: int) -> dict:
    import taichi as ti

    from intphys.sim.run import make_solver, simulate_trajectory

    ti.init(arch=ti.cpu, cpu_max_num_threads=threads, log_level=ti.WARN, offline_cache=True)
    p = _params(300)
    solver = make_solver(p, scene)
    start = time.perf_counter()
    traj = simulate_trajectory(p, scene, SETTING, 0, solver)
    return {
        "frames": traj.positions.shape[0],
        "particles": traj.positions.shape[1],
        "seconds": time.perf_counter() - start,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cores", type=int, default=2)
    ap.add_argument("--frames", type=int, default=30, help="recorded frames timed per measurement")
    ap.add_argument("--full", action="store_true", help="also time one whole 300-frame trajectory per scene")
    ap.add_argument("--scenes", nargs="*", default=list(SCENES))
    ap.add_argument("--profile", action="store_true", help="print Taichi's per-kernel profile (1 thread)")
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args()
    ctx = mp.get_context("spawn")
    rows = {}
    for scene in args.scenes:
        if args.profile:
            with ctx.Pool(1) as pool:
                pool.apply(measure, (scene, 1, args.frames, True))
            continue
        with ctx.Pool(1) as pool:
            one = pool.apply(measure, (scene, 1, args.frames))
        with ctx.Pool(1) as pool:
            threaded = pool.apply(measure, (scene, args.cores, args.frames))
        with ctx.Pool(args.cores) as pool:
            procs = pool.map(_measure_star, [(scene, 1, args.frames)] * args.cores)
        rows[scene] = {
            "particles": one["particles"],
            "1 thread": one["particle_steps_per_s"],
            f"1 process x {args.cores} threads": threaded["particle_steps_per_s"],
            f"{args.cores} processes x 1 thread": sum(r["particle_steps_per_s"] for r in procs),
        }
        if args.full:
            with ctx.Pool(1) as pool:
                rows[scene]["300-frame trajectory, s"] = pool.apply(full_trajectory, (scene, args.cores))["seconds"]
    if args.profile:
        return
    cols = list(next(iter(rows.values())).keys())
    print("| scene | " + " | ".join(cols) + " |")
    print("|---" * (len(cols) + 1) + "|")
    for scene, r in rows.items():
        cells = [
            f"{v / 1e6:.2f} M/s" if "thread" in c else (f"{v:.1f}" if isinstance(v, float) else str(v))
            for c, v in r.items()
        ]
        print(f"| {scene} | " + " | ".join(cells) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
