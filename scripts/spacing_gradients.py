"""How the spacing loss meets Adam: the first ``--steps`` steps of a scene's dynamics
training (the stage's Trainer, its batches and turns, from its seed), recording on every
batch the gradient norm of the Chamfer part (with the centroid term) and of sigma times
the spacing part (sigma 10 whatever ``--spacing-weight`` trains with, so the runs compare),
then Adam's second moment and the validation Chamfer.

    python scripts/spacing_gradients.py --scene GranularPush --points P --sim S \
        [--steps 300] [--spacing-weight 10] [--reduction sum|mean]

``--reduction mean`` trains with ``dynamics.spacing_reduction: mean`` for the scene: the
spacing loss divided by each object's point count (the scale of the Chamfer's means)
instead of the paper's sum.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from intphys.config import SCENES, load_params  # noqa: E402
from intphys.dynamics import train as dyn_train  # noqa: E402
from intphys.dynamics.data import load_episodes, split_trajectories  # noqa: E402
from intphys.io.sim import open_sim  # noqa: E402
from intphys.points.store import open_points  # noqa: E402
from intphys.runtime import tune_allocator  # noqa: E402

SIGMA = 10.0  # the paper's weight, for the recorded spacing gradient


def norm(grads: tuple[torch.Tensor | None, ...]) -> float:
    return float(torch.sqrt(sum((g.double() ** 2).sum() for g in grads if g is not None)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--params", default=str(ROOT / "params.yaml"))
    ap.add_argument("--scene", required=True, choices=SCENES)
    ap.add_argument("--points", required=True)
    ap.add_argument("--sim", required=True)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--spacing-weight", type=float, default=SIGMA)
    ap.add_argument("--reduction", choices=("sum", "mean"), default="sum")
    args = ap.parse_args()
    p = load_params(args.params)
    table = p.dynamics.spacing_reduction
    reduction = {**table, args.scene: {**table[args.scene], p.scale: args.reduction}}
    p = dataclasses.replace(p, dynamics=dataclasses.replace(p.dynamics, spacing_reduction=reduction))
    tune_allocator(mmap=False)
    torch.set_num_threads(p.dynamics.threads)
    pts, sims = open_points(args.points, args.scene), open_sim(args.sim, args.scene)
    train_ids, val_ids, _ = split_trajectories(sims, p.dynamics.sizes[p.scale].val_trajectories_per_setting)
    train, val = load_episodes(pts, sims, train_ids), load_episodes(pts, sims, val_ids or train_ids)
    trainer = dyn_train.Trainer(p, args.scene, train, val, Path("unused.pt"), spacing_weight=args.spacing_weight)
    params = list(trainer.model.parameters())
    rows = []
    windows_loss = dyn_train.windows_loss

    def recorded(model, episodes, windows, st, device="cpu", noise=None):
        out = windows_loss(model, episodes, windows, st, device, noise)
        if out["total"].requires_grad:  # a training batch, not validation
            g_c = torch.autograd.grad(out["chamfer"] + st.centroid_weight * out["centroid"], params,
                                      retain_graph=True, allow_unused=True)  # fmt: skip
            g_s = torch.autograd.grad(SIGMA * out["spacing"], params, retain_graph=True, allow_unused=True)
            rows.append((out["chamfer"].item(), out["spacing"].item(), norm(g_c), norm(g_s)))
        return out

    dyn_train.windows_loss = recorded
    for _ in range(args.steps):
        trainer.train_step()
    chamfer, spacing, g_c, g_s = (np.array(c) for c in zip(*rows, strict=True))
    active = spacing > 0
    v = torch.cat([s["exp_avg_sq"].flatten() for s in trainer.optimizer.state.values()]).sqrt()
    thirds = ", ".join(f"{c.mean():.5f}" for c in np.array_split(chamfer, 3))
    print(f"{args.scene}: {args.steps} steps, spacing weight {args.spacing_weight}, {args.reduction} over points")
    print(f"  spacing loss active on {active.sum()} of {len(rows)} batches")
    if active.any():
        ratio = g_s[active] / g_c[active]
        print(f"  |grad sigma*spacing| / |grad chamfer| there: median {np.median(ratio):.3g}, max {ratio.max():.3g}")
    print(f"  Adam sqrt(v): mean {float(v.mean()):.4g}, median {float(v.median()):.4g}")
    print(f"  training Chamfer by thirds: {thirds}; validation Chamfer {trainer.validate():.5f}")


if __name__ == "__main__":
    main()
