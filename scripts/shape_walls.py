"""The stage's trained dynamics checkpoint rolled out with ``dynamics.shape_walls`` off
and on: the validation trajectories (to their extracted points: what a choice without
the simulator could use) and the tests (to the particles: issue 6's metric), beside
static and follow_shape, with paired ratios over the trajectories (README, the dynamics
section, "Shape walls").

    python scripts/shape_walls.py --scene FluidPour --out /tmp/walls.json

Reads params.yaml and the stage's inputs and checkpoint under ``--root`` (``data/points``,
``data/sim``, ``models/dynamics``); writes only ``--out``. Each setting costs about the
stage's evaluation (30–40 s for FluidPour, 140 s for FluidCubeShake on 2 cores).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from intphys.config import SCENES, load_params  # noqa: E402
from intphys.dynamics.data import load_episodes, split_trajectories  # noqa: E402
from intphys.dynamics.evaluate import evaluate_split  # noqa: E402
from intphys.dynamics.train import load_dynamics, step_settings  # noqa: E402
from intphys.io.sim import open_sim  # noqa: E402
from intphys.metrics.paired import compare  # noqa: E402
from intphys.points.store import open_points  # noqa: E402
from intphys.report import paired_cell  # noqa: E402
from intphys.runtime import tune_allocator  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", required=True, choices=SCENES)
    ap.add_argument("--root", type=Path, default=ROOT, help="the checkout whose data and checkpoint are read")
    ap.add_argument("--out", required=True, type=Path)
    args = ap.parse_args()
    p = load_params(args.root / "params.yaml")
    ckpt = args.root / f"models/dynamics/{args.scene}.pt"
    if not ckpt.is_file():
        raise SystemExit(f"{ckpt}: no such checkpoint; run train_dynamics@{args.scene} first")
    sim = open_sim(args.root / f"data/sim/{args.scene}.zarr", args.scene)
    points = open_points(args.root / f"data/points/{args.scene}.zarr", args.scene)
    torch.set_num_threads(p.dynamics.threads)
    tune_allocator()  # as the stage
    _, val_ids, tests = split_trajectories(sim, p.dynamics.sizes[p.scale].val_trajectories_per_setting)
    splits = {"val": load_episodes(points, sim, val_ids, truth=True),
              **{n: load_episodes(points, sim, ids, truth=True) for n, ids in tests.items()}}  # fmt: skip
    model = load_dynamics(ckpt, p, args.scene)
    st0 = step_settings(p, args.scene)
    out: dict[str, dict] = {}
    for walls in (False, True):
        st = dataclasses.replace(st0, walls=walls)
        t0 = time.perf_counter()
        with torch.no_grad():
            out["on" if walls else "off"] = {s: evaluate_split(model, eps, st)[0] for s, eps in splits.items()}
        print(f"walls {'on' if walls else 'off'}: {time.perf_counter() - t0:.1f} s", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))
    print("split (target) | static | follow_shape | off | on | on over off")
    for s in splits:
        tgt = "extracted" if s == "val" else "truth"  # validation: no particles a choice could use
        off, on = out["off"][s], out["on"][s]
        row = [f"{s} ({tgt})"] + [f"{off[k][tgt]['chamfer_mean']:.5f}" for k in ("static", "follow_shape", "model")]
        row.append(f"{on['model'][tgt]['chamfer_mean']:.5f}")
        row.append(paired_cell(compare(on, "model", off, "model", target=tgt)))
        print(" | ".join(row))
        for trivial in ("static", "follow_shape"):
            print(f"    over {trivial}: off {paired_cell(compare(off, 'model', off, trivial, target=tgt))}; "
                  f"on {paired_cell(compare(on, 'model', off, trivial, target=tgt))}")  # fmt: skip


if __name__ == "__main__":
    main()
