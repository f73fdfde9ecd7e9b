"""Rollout settings on a scene's trained dynamics model: for each frame average (turns)
and precision of the products (``dynamics.frame_average``, ``dynamics.rollout_dtype``),
the horizon-mean Chamfer of the open-loop rollouts of the validation trajectories against
their extracted points (what a setting may be chosen by: no test data involved), of the
test (InD) and Extrapolate (OoD) trajectories against the simulator's particles (what the
quality target reads), and the median wall time of one rollout step (graph building,
the network, the rigid fit) on the scene's own graphs. Needs the scene's points, sim
store and dynamics checkpoint (``dvc repro train_dynamics@<Scene>``).

    python benchmarks/bench_rollouts.py --scene FluidCubeShake [--turns 1 2 4] [--dtypes float32 bfloat16]
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from intphys.config import SCENES, load_params  # noqa: E402
from intphys.dynamics import rollout as rollout_module  # noqa: E402
from intphys.dynamics.data import load_episodes, split_trajectories  # noqa: E402
from intphys.dynamics.evaluate import evaluate_split  # noqa: E402
from intphys.dynamics.train import load_dynamics, step_settings  # noqa: E402
from intphys.io.sim import open_sim  # noqa: E402
from intphys.points.store import open_points  # noqa: E402
from intphys.runtime import tune_allocator  # noqa: E402


def timed(step, times: list[float]):
    """``step`` that appends each call's seconds to ``times``."""

    def wrapped(*args, **kwargs):
        t0 = time.perf_counter()
        out = step(*args, **kwargs)
        times.append(time.perf_counter() - t0)
        return out

    return wrapped


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scene", required=True, choices=SCENES)
    ap.add_argument("--params", default=str(ROOT / "params.yaml"))
    ap.add_argument("--turns", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"], choices=["float32", "bfloat16"])
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    tune_allocator()
    p = load_params(args.params)
    scene = args.scene
    points = open_points(ROOT / f"data/points/{scene}.zarr")
    sim = open_sim(ROOT / f"data/sim/{scene}.zarr")
    model = load_dynamics(ROOT / f"models/dynamics/{scene}.pt", p, scene)  # refused if trained under other params
    _, val_ids, tests = split_trajectories(sim, p.dynamics.sizes[p.scale].val_trajectories_per_setting)
    splits = {"val": load_episodes(points, sim, val_ids)}
    splits.update({k: load_episodes(points, sim, v, truth=True) for k, v in tests.items()})
    base = step_settings(p, scene)
    print(f"{scene}: params' rollouts: {base.turns} turns, {base.dtype}; "
          f"{len(splits['val'])} validation, {len(splits['ind'])} InD, {len(splits['ood'])} OoD trajectories; "
          f"{args.threads} threads")
    print("turns | dtype | validation (extracted) | InD (particles) | OoD (particles) | step ms (median) | steps")
    trivial: dict[str, list[float]] = {}
    for turns in args.turns:
        for dtype in args.dtypes:
            st = dataclasses.replace(base, turns=turns, dtype=dtype)
            times: list[float] = []
            plain = rollout_module.model_step
            rollout_module.model_step = timed(plain, times)
            try:
                cells = []
                for name, eps in splits.items():
                    summary, _, _ = evaluate_split(model, eps, st)
                    target = "extracted" if name == "val" else "truth"
                    cells.append(summary["model"][target]["chamfer_mean"])
                    for k in ("static", "follow_shape"):
                        trivial.setdefault(k, []).append(summary[k][target]["chamfer_mean"])
            finally:
                rollout_module.model_step = plain
            print(f"{turns} | {dtype} | " + " | ".join(f"{c:.5f}" for c in cells)
                  + f" | {1e3 * statistics.median(times):.1f} | {len(times)}")
    for k, v in trivial.items():
        print(f"{k} | - | " + " | ".join(f"{c:.5f}" for c in v[: len(splits)]) + " | - | -")


if __name__ == "__main__":
    main()
