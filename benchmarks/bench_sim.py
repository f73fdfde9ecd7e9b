"""Simulation speed at the paper's particle counts: particle-steps per second per scene.

A particle-step is one particle advanced by one solver substep with the shipped number
of constraint iterations. Measured, in interleaved rounds so that the noise of this
shared machine falls on every mode alike: one process of one thread; one process with
N threads; N processes of one thread (how the simulate stage runs: one trajectory per
worker); and, for comparison, N processes at another iteration count. Compilation and
settling are excluded. With --full, one whole paper-size trajectory (300 frames plus
settling, one process with N threads) is timed per scene.

    python benchmarks/bench_sim.py [--cores 2] [--frames 20] [--repeat 3] [--full]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from intphys.config import SCENES, load_params  # noqa: E402

SETTING = "Env4"  # the largest in-distribution setting of each scene


def _params(frames: int, iterations: int | None = None):
    p = load_params(Path(__file__).resolve().parents[1] / "params.yaml")
    p = dataclasses.replace(p, scale="paper")
    if iterations is not None:
        solver = dataclasses.replace(p.simulate.solver, iterations=iterations)
        p = dataclasses.replace(p, simulate=dataclasses.replace(p.simulate, solver=solver))
    scales = dict(p.scales)
    scales["paper"] = dataclasses.replace(scales["paper"], frames_per_trajectory=frames)
    return dataclasses.replace(p, scales=scales)


def measure(scene: str, threads: int, frames: int, profile: bool = False, iterations: int | None = None) -> dict:
    """Particle-steps per second of the recorded frames (settling and compilation excluded)."""
    import taichi as ti

    from intphys.sim.run import make_solver, substeps
    from intphys.sim.scenes import build_scene

    ti.init(arch=ti.cpu, cpu_max_num_threads=threads, log_level=ti.WARN, offline_cache=True, kernel_profiler=profile)
    p = _params(frames, iterations)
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


def full_trajectory(scene: str, threads: int, iterations: int | None = None) -> dict:
    import taichi as ti

    from intphys.sim.run import make_solver, simulate_trajectory

    ti.init(arch=ti.cpu, cpu_max_num_threads=threads, log_level=ti.WARN, offline_cache=True)
    p = _params(300, iterations)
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
    ap.add_argument("--frames", type=int, default=20, help="recorded frames timed per measurement")
    ap.add_argument("--repeat", type=int, default=3, help="rounds; each reports its best and median")
    ap.add_argument("--full", action="store_true", help="also time one whole 300-frame trajectory per scene")
    ap.add_argument("--scenes", nargs="*", default=list(SCENES))
    ap.add_argument("--profile", action="store_true", help="print Taichi's per-kernel profile (1 thread)")
    ap.add_argument("--iterations", type=int, help="override the shipped solver iterations")
    ap.add_argument(
        "--compare-iterations",
        type=int,
        default=3,
        help="also measure the multi-process mode with this many iterations (0: skip)",
    )
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args()
    ctx = mp.get_context("spawn")
    shipped = _params(args.frames, args.iterations).simulate.solver.iterations
    if args.profile:
        for scene in args.scenes:
            with ctx.Pool(1) as pool:
                pool.apply(measure, (scene, 1, args.frames, True, args.iterations))
        return
    modes = {
        "1 thread": (1, 1, args.iterations),
        f"1 process x {args.cores} threads": (1, args.cores, args.iterations),
        f"{args.cores} processes x 1 thread": (args.cores, 1, args.iterations),
    }
    if args.compare_iterations and args.compare_iterations != shipped:
        modes[f"{args.cores} processes, {args.compare_iterations} iterations"] = (
            args.cores,
            1,
            args.compare_iterations,
        )
    rows: dict = {}
    for scene in args.scenes:
        samples: dict[str, list[float]] = {m: [] for m in modes}
        particles = 0
        for _ in range(args.repeat):  # interleaved, so a noisy minute hits every mode alike
            for mode, (procs, threads, iters) in modes.items():
                with ctx.Pool(procs) as pool:
                    res = pool.map(_measure_star, [(scene, threads, args.frames, False, iters)] * procs)
                particles = res[0]["particles"]
                samples[mode].append(sum(r["particle_steps_per_s"] for r in res))
        rows[scene] = {"particles": particles, "samples": samples}
        if args.full:
            with ctx.Pool(1) as pool:
                full = pool.apply(full_trajectory, (scene, args.cores, args.iterations))
            rows[scene]["300-frame trajectory, s"] = full["seconds"]
    print(f"particle-steps/s, best (median) of {args.repeat} interleaved rounds; shipped iterations: {shipped}")
    cols = list(modes) + (["300-frame trajectory (1 process), s"] if args.full else [])
    print("| scene | particles | " + " | ".join(cols) + " |")
    print("|---" * (len(cols) + 2) + "|")
    for scene, r in rows.items():
        cells = [f"{max(v) / 1e6:.2f} M ({statistics.median(v) / 1e6:.2f} M)" for v in r["samples"].values()]
        if args.full:
            cells.append(f"{r['300-frame trajectory, s']:.1f}")
        print(f"| {scene} | {r['particles']} | " + " | ".join(cells) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
