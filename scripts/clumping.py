"""How unevenly a dynamics model's rollouts spread their points, the failure the paper's
spacing loss is for ("some points stick too close to each other"): for every rollout
store given, per split, the share of object points whose nearest other point of the same
object is closer than ``--d-min``, and their median nearest-neighbour distance, over all
rolled-out frames; the extracted points of the same frames beside them (the targets).

    python scripts/clumping.py --points data/points/S.zarr NAME=data/rollouts/S.zarr ... [--d-min 0.08]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from intphys.points.store import open_points, read_points  # noqa: E402


def nearest_gaps(points: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Each point's distance to the nearest other point of its label (objects of one point: none)."""
    out = []
    for lab in np.unique(labels):
        x = points[labels == lab]
        if len(x) > 1:
            out.append(cKDTree(x).query(x, k=2)[0][:, 1])
    return np.concatenate(out) if out else np.zeros(0)


def split_gaps(store, ids: list[str], frames: dict[str, range]) -> np.ndarray:
    gaps = []
    for t in ids:
        traj = read_points(store, t)
        gaps += [nearest_gaps(*traj[f]) for f in frames[t]]
    return np.concatenate(gaps) if gaps else np.zeros(0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", required=True, help="the extracted points the rollouts started from")
    ap.add_argument("--d-min", type=float, default=0.08)
    ap.add_argument("rollouts", nargs="+", help="NAME=path of a rollouts store")
    args = ap.parse_args()
    named = [r.split("=", 1) for r in args.rollouts]
    if any(len(n) != 2 for n in named):
        sys.exit("clumping: give each rollouts store as NAME=path")
    stores = {name: open_points(path) for name, path in named}
    first = next(iter(stores.values()))
    by_split: dict[str, list[str]] = {}
    frames: dict[str, range] = {}
    for t in sorted(first["trajectories"]):
        attrs = first[f"trajectories/{t}"].attrs
        if attrs["start"] is None:
            continue
        by_split.setdefault(attrs["split"], []).append(t)
        frames[t] = range(attrs["start"] + 1, first[f"trajectories/{t}/offsets"].shape[0] - 1)  # predicted frames
    sources = {"extracted": open_points(args.points), **stores}
    for split, ids in by_split.items():
        print(f"{split} ({len(ids)} trajectories):")
        for name, store in sources.items():
            g = split_gaps(store, ids, frames)
            print(f"  {name}: {np.mean(g < args.d_min):.3f} of {len(g)} points closer than {args.d_min} "
                  f"to their object's nearest other point; median gap {np.median(g):.4f}")  # fmt: skip


if __name__ == "__main__":
    main()
