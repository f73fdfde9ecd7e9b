"""Render speed: wall time of one 6-view frame at 128 x 128 (shaded rgb + true labels +
colour-prior mask, the water surface or grain instances rebuilt per frame), and images
per second, for a 5,125-particle FluidPour (Env1 at the paper's counts) and a
12,167-particle GranularPush (Extrapolate).

Frames are the last of a 3-second paper-scale simulation (not timed), mid-pour and
mid-push. Rendering runs in one
process with llvmpipe at 1 and at N rasteriser threads, in interleaved rounds so the
noise of this shared machine falls on both alike; the render stage itself runs N
single-threaded workers, one trajectory each.

    python benchmarks/bench_render.py [--size 128] [--frames 12] [--sim-frames 30] [--rounds 3] [--threads 2]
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

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from intphys.config import load_params  # noqa: E402

CASES = [("FluidPour", "Env1"), ("GranularPush", "Extrapolate")]


def _params(frames: int, size: int):
    """Paper scale, ``frames`` frames 0.1 s apart, images ``size`` pixels square."""
    p = load_params(Path(__file__).resolve().parents[1] / "params.yaml")
    p = dataclasses.replace(p, scale="paper")
    scales = dict(p.scales)
    scales["paper"] = dataclasses.replace(scales["paper"], frames_per_trajectory=frames, frame_dt_s=0.1)
    sizes = dict(p.render.image_size)
    sizes["paper"] = size
    return dataclasses.replace(p, scales=scales, render=dataclasses.replace(p.render, image_size=sizes))


def simulate(scene: str, setting: str, frames: int, size: int) -> dict:
    from intphys.sim.run import init_taichi, make_solver, simulate_trajectory

    init_taichi("cpu", 2)
    p = _params(frames, size)
    return simulate_trajectory(p, scene, setting, 0, make_solver(p, scene)).as_record()


def measure(scene: str, traj: dict, threads: int, frames: int, size: int) -> dict:
    from intphys.render.colour_prior import colour_mask, prior_ranges
    from intphys.render.run import make_renderer, set_rasteriser_threads

    set_rasteriser_threads(threads)
    p = _params(frames, size)
    r = make_renderer(p, scene)
    r.begin(traj)
    total = len(traj["particles/position"])
    r.render(total - frames - 1)  # shader compilation
    ranges = prior_ranges(p.render.colour_prior, scene)
    times = []
    for f in range(total - frames, total):  # the last frames: the water is pouring
        t0 = time.perf_counter()
        rgb, _ = r.render(f)
        colour_mask(rgb, ranges)
        times.append(time.perf_counter() - t0)
    r.close()
    n = int((traj["particles/material"] != 1).sum())
    return {"particles": n, "views": len(rgb), "s_per_frame": statistics.median(times), "best": min(times)}


def _run(q, *args):
    q.put(measure(*args))


def in_process(*args) -> dict:
    """Each measurement in a fresh process: llvmpipe reads its thread count once."""
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    proc = ctx.Process(target=_run, args=(q, *args))
    proc.start()
    out = q.get()
    proc.join()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--frames", type=int, default=12, help="frames timed, the last of the simulation")
    ap.add_argument("--sim-frames", type=int, default=30, help="simulated frames, 0.1 s apart")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    trajs = {scene: simulate(scene, setting, args.sim_frames, args.size) for scene, setting in CASES}
    results: dict[str, dict[int, list[dict]]] = {s: {1: [], args.threads: []} for s, _ in CASES}
    for _ in range(args.rounds):
        for scene, _setting in CASES:
            for threads in (1, args.threads):
                results[scene][threads].append(in_process(scene, trajs[scene], threads, args.frames, args.size))
    report = {}
    for scene, by_threads in results.items():
        row = {"particles": by_threads[1][0]["particles"], "size": args.size}
        for threads, runs in by_threads.items():
            med = statistics.median(r["s_per_frame"] for r in runs)
            best = min(r["best"] for r in runs)
            row[f"{threads}_thread_s_per_6view_frame"] = round(med, 4)
            row[f"{threads}_thread_best_s"] = round(best, 4)
            row[f"{threads}_thread_images_per_s"] = round(runs[0]["views"] / med, 1)
        one, many = row["1_thread_s_per_6view_frame"], row[f"{args.threads}_thread_s_per_6view_frame"]
        row["thread_speedup"] = round(one / many, 2)
        report[scene] = row
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
