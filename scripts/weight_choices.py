"""Which of one dynamics training's weights roll out best: a copy of the weights every
``--every`` steps and exponential moving averages of them (``--ema`` decays), each rolled
out open loop on the validation trajectories (to their extracted points: what a choice
without the simulator could use) and on the test trajectories (to the particles: issue
6's metric), beside follow_shape and static. The training is the stage's, bit for bit:
the copies and averages draw no random numbers (docs/dynamics.md, "Choosing
FluidCubeShake's weights by validation rollouts").

    python scripts/weight_choices.py --scene FluidCubeShake --seed 1 --out /tmp/choices

Reads params.yaml and the stage's inputs (``data/points``, ``data/sim``); writes only
``--out/choices.json``. Each rolled-out copy costs the stage's evaluation (about 100 s
for FluidCubeShake on 2 cores).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from intphys.config import SCENES, load_params  # noqa: E402
from intphys.dynamics.data import load_episodes, split_trajectories  # noqa: E402
from intphys.dynamics.evaluate import evaluate_split  # noqa: E402
from intphys.dynamics.train import Trainer, step_settings  # noqa: E402
from intphys.io.sim import open_sim  # noqa: E402
from intphys.metrics.paired import compare  # noqa: E402
from intphys.points.store import open_points  # noqa: E402
from intphys.runtime import tune_allocator  # noqa: E402


def print_row(name: str, r: dict, predictor: str) -> None:
    """One predictor's horizon means: validation to the extracted points, tests to the particles."""
    print(f"{name:>14} | {r['val'][predictor]['extracted']['chamfer_mean']:.5f} | "
          f"{r['ind'][predictor]['truth']['chamfer_mean']:.5f} / {r['ood'][predictor]['truth']['chamfer_mean']:.5f}",
          flush=True)  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", required=True, choices=SCENES)
    ap.add_argument("--params", default=str(ROOT / "params.yaml"))
    ap.add_argument("--seed", type=int, help="instead of params' seed")
    ap.add_argument("--every", type=int, default=100, help="steps between the copies (and the last step)")
    ap.add_argument("--ema", type=float, nargs="*", default=[0.99, 0.998], help="decays of the averages")
    ap.add_argument("--max-steps", type=int, help="stop training there (a smoke run)")
    ap.add_argument("--limit", type=int, help="roll out the first this many trajectories of each split (a smoke run)")
    ap.add_argument("--out", required=True, type=Path)
    args = ap.parse_args()
    p = load_params(args.params)
    if args.seed is not None:
        p = dataclasses.replace(p, seed=args.seed)
    points = open_points(ROOT / f"data/points/{args.scene}.zarr", args.scene)
    sim = open_sim(ROOT / f"data/sim/{args.scene}.zarr", args.scene)
    torch.set_num_threads(p.dynamics.threads)
    tune_allocator()  # as the stage: the per-edge tensors' page faults
    train_ids, val_ids, tests = split_trajectories(sim, p.dynamics.sizes[p.scale].val_trajectories_per_setting)
    train = load_episodes(points, sim, train_ids)
    val = load_episodes(points, sim, val_ids or train_ids, truth=True)
    args.out.mkdir(parents=True, exist_ok=True)
    tr = Trainer(p, args.scene, train, val, args.out / "checkpoint.pt")
    if args.max_steps is not None:
        tr.total_steps = min(tr.total_steps, args.max_steps)
    copies: dict[str, dict] = {}
    ema = {d: {k: v.detach().clone() for k, v in tr.model.state_dict().items()} for d in args.ema}

    def on_log(step: int, row: dict) -> None:
        state = tr.model.state_dict()
        for d, avg in ema.items():
            for k, v in state.items():
                if v.dtype.is_floating_point:
                    avg[k].mul_(d).add_(v.detach(), alpha=1 - d)
                else:
                    avg[k].copy_(v)
        if step % args.every == 0 or step == tr.total_steps:
            copies[f"step {step}"] = copy.deepcopy(state)

    tr.on_log = on_log
    tr.run()
    copies |= {f"average {d:g}": avg for d, avg in ema.items()}
    st = step_settings(p, args.scene)  # the test rollouts' steps
    splits = {"val": val, **{n: load_episodes(points, sim, ids, truth=True) for n, ids in tests.items()}}
    splits = {n: eps[: args.limit] for n, eps in splits.items()}
    model = copy.deepcopy(tr.model).eval()
    out: dict = {"scene": args.scene, "seed": p.seed, "steps": tr.step, "weights": {}}
    print(f"{'weights':>14} | validation to the extracted points | tests to the particles, InD / OoD")
    for name, state in copies.items():
        model.load_state_dict(state)
        out["weights"][name] = {s: evaluate_split(model, eps, st)[0] for s, eps in splits.items()}
        print_row(name, out["weights"][name], "model")
        (args.out / "choices.json").write_text(json.dumps(out, indent=1))
    r = next(iter(out["weights"].values()))
    for trivial in ("follow_shape", "static"):
        print_row(trivial, r, trivial)
    print("each weights' tests over follow_shape's (ratio of the means over the trajectories; trajectories won):")
    for name, w in out["weights"].items():
        cells = []
        for s in ("ind", "ood"):
            c = compare(w[s], "model", r[s], "follow_shape")
            cells.append(f"{c['ratio']:.3f} ({c['wins']} of {c['trajectories']})")
        print(f"{name:>14} | {cells[0]} / {cells[1]}")


if __name__ == "__main__":
    main()
