"""Dynamics speed: one rollout step (graph building with a KD-tree, then the network,
rigid constraint included) for graphs of 300 and 700 object nodes with about 25
neighbours each, at the default model size (150 hidden, L from params), no autograd,
beside the floor that the per-edge products alone set on this machine (2 + L products of
(E, 152) by (152, 152), the padded width the rollouts run at, at the best rate of that
product measured in the same run),
with the allocator tuned as the dynamics stages tune it (``--default-allocator``: glibc's
defaults, to measure what the tuning is worth).

With ``--train``, also a training step on the same graphs (forward, backward of a squared
sum of the prediction, Adam), which the stages' wall time is mostly made of. With
``--turns K``, also the network averaged over K turns about the vertical axis, as the
rollouts of the scenes with ``dynamics.frame_average: K`` run it. With ``--pad-compare``,
the network step as the rollouts run it (the hidden width padded to a multiple of 8,
``PAD_MULTIPLE``, the edges in receiver order for segment sums) against training's path
(unpadded, ``index_add_``), in alternating rounds of one run. With ``--bfloat16``,
also the steps with their products in bfloat16 (``dynamics.rollout_dtype``), each beside
the float32 step in the same run, with the bfloat16 step's difference from the float32
one, relative to the size of one plain float32 step (the predictor's last layer drawn at
random: it starts at zero).

    python benchmarks/bench_dynamics.py [--threads 2] [--repeats 30] [--default-allocator] [--train] [--turns 4]
                                        [--bfloat16] [--pad-compare]
"""

from __future__ import annotations

import argparse
import copy
import functools
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from intphys.config import load_params  # noqa: E402
from intphys.dynamics import model as model_module  # noqa: E402
from intphys.dynamics.graph import build_graph  # noqa: E402
from intphys.dynamics.model import DynamicsNet, padded_width  # noqa: E402
from intphys.labels import CUBE0, FLUID  # noqa: E402
from intphys.runtime import tune_allocator  # noqa: E402


def scene(nodes: int, neighbours: float, radius: float, history: int, rng: np.random.Generator):
    """Object points uniform in a box sized for ``neighbours`` within ``radius`` (one
    cube of 27 points among fluid), on a floor of shape points."""
    side = (nodes * 4.0 / 3.0 * np.pi * radius**3 / neighbours) ** (1 / 3)
    pts = rng.uniform(0, side, (nodes, 3)).astype(np.float32)
    labels = np.full(nodes, FLUID, np.uint8)
    labels[:27] = CUBE0
    g = np.arange(0, side, 0.08)
    floor = np.stack(np.meshgrid(g, g, [-0.02], indexing="ij"), -1).reshape(-1, 3).astype(np.float32)
    hist = rng.normal(scale=0.01, size=(len(floor), history, 3)).astype(np.float32)
    nxt = rng.normal(scale=0.01, size=(len(floor), 3)).astype(np.float32)
    return pts, labels, floor, hist, nxt


def edge_products(edges: int, hidden: int, steps: int, repeats: int = 10) -> float:
    """Seconds for Q_e's two last layers and P_e's g^{l-1} term: what no split removes."""
    hidden = padded_width(hidden)
    x, w, out = torch.randn(edges, hidden), torch.randn(hidden, hidden), torch.empty(edges, hidden)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        torch.mm(x, w, out=out)
        best = min(best, time.perf_counter() - t0)
    return (2 + steps) * best


def train_step(model: DynamicsNet, g, repeats: int) -> float:
    """Median seconds of forward, backward and an Adam step (on a copy of the model)."""
    m = copy.deepcopy(model).train()
    torch.nn.init.normal_(m.predictor[-1].weight, std=0.1)  # zero-initialised: no gradient would reach below it
    opt = torch.optim.Adam(m.parameters(), 1e-4)
    times = []
    for r in range(repeats + 3):
        t0 = time.perf_counter()
        opt.zero_grad()
        m(g).square().sum().backward()
        opt.step()
        if r >= 3:
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


def step_ms(step, repeats: int) -> float:
    """Median milliseconds of ``step()`` after 3 warm-up calls."""
    times = []
    for r in range(repeats + 3):
        t0 = time.perf_counter()
        step()
        if r >= 3:
            times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def pad_compare(model: DynamicsNet, g, rounds: int) -> dict:
    """Median seconds of the network step (no autograd) keyed by PAD_MULTIPLE (1: no
    padding, which runs training's path; the module's own: the rollouts'), measured in
    alternating rounds."""
    pads = (1, model_module.PAD_MULTIPLE)
    times = {p: [] for p in pads}
    try:
        with torch.no_grad():
            for r in range(rounds + 2):
                for p in pads:
                    model_module.PAD_MULTIPLE = p
                    model(g)  # pads the weights once, as a rollout's first step does
                    t0 = time.perf_counter()
                    model(g)
                    if r >= 2:  # warm-up
                        times[p].append(time.perf_counter() - t0)
    finally:
        model_module.PAD_MULTIPLE = pads[1]
    return {p: statistics.median(v) for p, v in times.items()}


def random_last(model: DynamicsNet) -> DynamicsNet:
    """A copy whose predictor's last layer is drawn at random (it starts at zero)."""
    m = copy.deepcopy(model)
    torch.manual_seed(1)
    torch.nn.init.normal_(m.predictor[-1].weight, std=0.1)
    return m


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--default-allocator", action="store_true", help="leave glibc's malloc settings alone")
    ap.add_argument("--train", action="store_true", help="also time a training step on the same graphs")
    ap.add_argument("--turns", type=int, default=1, help="also time the network averaged over this many turns")
    ap.add_argument("--bfloat16", action="store_true", help="also time the steps with bfloat16 products")
    ap.add_argument("--pad-compare", action="store_true", help="also time the rollouts' path against training's")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    tuned = not args.default_allocator and tune_allocator()
    p = load_params(ROOT / "params.yaml")
    d = p.dynamics
    torch.manual_seed(0)
    radius = 0.15
    model = DynamicsNet(d.history, d.hidden, d.propagation_steps, 0.03, radius).eval()
    rng = np.random.default_rng(0)
    print(f"hidden {d.hidden}, L = {d.propagation_steps}, history {d.history}, {args.threads} threads, "
          f"allocator {'tuned' if tuned else 'glibc defaults'}")
    print("nodes | edges (object + shape) | neighbours | graph ms | network ms | step ms | per-edge products ms "
          "| target")
    for nodes, target in ((300, 20.0), (700, 50.0)):
        # 33 in the bulk gives about 25 on average, the box faces having fewer
        pts, labels, floor, hist, nxt = scene(nodes, 33.0, radius, d.history, rng)
        x = torch.as_tensor(pts)
        zeros = torch.zeros(nodes, d.history, 3)
        graph_t, net_t, step_t = [], [], []
        with torch.no_grad():
            for r in range(args.repeats + 3):
                t0 = time.perf_counter()
                g = build_graph(x, labels, zeros, floor, hist, nxt, radius)
                t1 = time.perf_counter()
                model(g)
                t2 = time.perf_counter()
                if r >= 3:  # warm-up
                    graph_t.append(t1 - t0)
                    net_t.append(t2 - t1)
                    step_t.append(t2 - t0)
        obj = int((g.senders < nodes).sum())  # object-object edges (shapes only send)
        nb = obj / nodes
        print(f"{nodes} | {len(g.receivers)} | {nb:.1f} | {1e3 * statistics.median(graph_t):.1f} | "
              f"{1e3 * statistics.median(net_t):.1f} | {1e3 * statistics.median(step_t):.1f} | "
              f"{1e3 * edge_products(len(g.receivers), d.hidden, d.propagation_steps):.1f} | <= {target:.0f} ms")
        for turns in sorted({1, args.turns}) if args.bfloat16 else [args.turns] if args.turns > 1 else []:
            ms = {}
            for dtype in (torch.float32, torch.bfloat16) if args.bfloat16 else (torch.float32,):
                step = functools.partial(lambda t, dt, *a: model(build_graph(*a), t, dt), turns, dtype,
                                         x, labels, zeros, floor, hist, nxt, radius)  # fmt: skip
                with torch.no_grad():
                    ms[dtype] = step_ms(step, args.repeats)
            line = f"{nodes} nodes: step over {turns} turn{'s' * (turns > 1)}: float32 {ms[torch.float32]:.1f} ms"
            if args.bfloat16:
                m = random_last(model)
                with torch.no_grad():
                    ref, low, one = m(g, turns), m(g, turns, torch.bfloat16), m(g)
                # against one plain step's size: a random network's turns partly cancel in their mean
                diff = float((low - ref)[:nodes].norm() / one[:nodes].norm())
                line += (f", bfloat16 {ms[torch.bfloat16]:.1f} ms ({ms[torch.float32] / ms[torch.bfloat16]:.2f}x; "
                         f"difference {diff:.2%} of a float32 step) | <= {target:.0f} ms")
            print(line)
        if args.pad_compare:
            net, one, pad = pad_compare(model, g, args.repeats), 1, model_module.PAD_MULTIPLE
            print(f"{nodes} nodes: network step, training's path ({d.hidden} wide, index_add_) -> rollouts' "
                  f"({padded_width(d.hidden)} wide, receiver order): "
                  f"{1e3 * net[one]:.1f} -> {1e3 * net[pad]:.1f} ms ({net[one] / net[pad]:.2f}x)")
        if args.train:
            print(f"{nodes} nodes: training step {1e3 * train_step(model, g, args.repeats):.1f} ms")


if __name__ == "__main__":
    main()
