"""Dynamics speed: one rollout step (graph building with a KD-tree, then the network,
rigid constraint included) for graphs of 300 and 700 object nodes with about 25
neighbours each, at the default model size (150 hidden, L from params), no autograd,
beside the floor that the per-edge products alone set on this machine (2 + L products of
(E, 152) by (152, 152), the padded width the rollouts run at, at the best rate of that
product measured in the same run),
with the allocator tuned as the dynamics stages tune it (``--default-allocator``: glibc's
defaults, to measure what the tuning is worth).

With ``--train``, also a training step on the same graphs (forward, backward of a squared
sum of the prediction, Adam), which the stages' wall time is mostly made of: training's
path (padded to ``PAD_MULTIPLE`` where ``padded_training_exact``) against the plain
modules, in alternating rounds on two copies, and whether their weights stay equal. With
``--turns K``, also the network averaged over K turns about the vertical axis, as the
rollouts of the scenes with ``dynamics.frame_average: K`` run it. With ``--pad-compare``,
the network step as the rollouts run it (the hidden width padded to a multiple of 8,
``PAD_MULTIPLE``, the edges in receiver order for segment sums) against the plain path
(unpadded, ``index_add_``), in alternating rounds of one run. With ``--bfloat16``,
also the steps with their products in bfloat16 (``dynamics.rollout_dtype``), each beside
the float32 step in the same run, with the bfloat16 step's difference from the float32
one, relative to the size of one plain float32 step (the predictor's last layer drawn at
random: it starts at zero).

With ``--windows SCENE --points P --sim S`` instead, the stage's own training steps on
that scene's windows (``Trainer.train_step``: two-step rollouts, the Chamfer and spacing
losses, Adam; extracted points from an extract_points store): training's path against the
plain modules, alternating step by step on two trainers of the same seed, and whether
their weights stay equal.

    python benchmarks/bench_dynamics.py [--threads 2] [--repeats 30] [--default-allocator] [--train] [--turns 4]
                                        [--bfloat16] [--pad-compare]
    python benchmarks/bench_dynamics.py --windows GranularPush --points data/points/GranularPush.zarr
                                        --sim data/sim/GranularPush.zarr [--repeats 30]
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


def train_compare(model: DynamicsNet, g, repeats: int) -> tuple[dict[str, float], bool]:
    """Median seconds of forward, backward and an Adam step, keyed by the path: the
    training's (``raw_displacement``: padded where ``padded_training_exact``) and the
    plain one (the modules as they are), on two copies of the model in alternating
    rounds; and whether the copies' weights are still equal bit for bit after them."""
    copies = {}
    for name in ("training", "plain"):
        m = copy.deepcopy(model).train()
        # zero-initialised, the last layer would let no gradient reach below it
        torch.nn.init.normal_(m.predictor[-1].weight, generator=torch.Generator().manual_seed(1), std=0.1)
        if name == "plain":
            m.raw_displacement = m.plain_displacement
        copies[name] = (m, torch.optim.Adam(m.parameters(), 1e-4))

    def step(m: DynamicsNet, opt: torch.optim.Optimizer) -> None:
        opt.zero_grad()
        m(g).square().sum().backward()
        opt.step()

    times = alternating({name: functools.partial(step, *c) for name, c in copies.items()}, repeats, 3)
    return times, same_weights(*(m for m, _ in copies.values()))


def windows_compare(scene_name: str, points: str, sim: str, steps: int) -> tuple[dict[str, float], bool]:
    """Median seconds of the stage's training step on ``scene_name``'s own windows, keyed
    by the path (training's, plain), alternating step by step on two trainers built
    alike; and whether their weights are still equal bit for bit after ``steps`` each."""
    from intphys.dynamics.data import load_episodes, split_trajectories
    from intphys.dynamics.train import Trainer
    from intphys.io.sim import open_sim
    from intphys.points.store import open_points

    p = load_params(ROOT / "params.yaml")
    pts, sims = open_points(points, scene_name), open_sim(sim, scene_name)
    train_ids, val_ids, _ = split_trajectories(sims, p.dynamics.sizes[p.scale].val_trajectories_per_setting)
    train, val = load_episodes(pts, sims, train_ids), load_episodes(pts, sims, val_ids or train_ids)
    trainers = {name: Trainer(p, scene_name, train, val, Path("unused.pt")) for name in ("training", "plain")}
    plain = trainers["plain"].model
    plain.raw_displacement = plain.plain_displacement  # instance attribute: shadows the method
    times = alternating({name: t.train_step for name, t in trainers.items()}, steps, 2)
    return times, same_weights(*(t.model for t in trainers.values()))


def alternating(steps: dict, rounds: int, warmup: int) -> dict[str, float]:
    """Median seconds of each named ``step()``, the steps called in turn, round after
    round, the first ``warmup`` rounds not counted."""
    times = {name: [] for name in steps}
    for r in range(rounds + warmup):
        for name, step in steps.items():
            t0 = time.perf_counter()
            step()
            if r >= warmup:
                times[name].append(time.perf_counter() - t0)
    return {name: statistics.median(v) for name, v in times.items()}


def same_weights(a: DynamicsNet, b: DynamicsNet) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a.parameters(), b.parameters(), strict=True))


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
    padding, the plain path; the module's own: the rollouts'), measured in alternating
    rounds."""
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
    ap.add_argument("--windows", metavar="SCENE", help="instead: training steps on this scene's own windows")
    ap.add_argument("--points", help="with --windows: its extract_points store")
    ap.add_argument("--sim", help="with --windows: its simulate store")
    args = ap.parse_args()
    if args.windows and not (args.points and args.sim):
        ap.error("--windows needs --points and --sim")
    torch.set_num_threads(args.threads)
    tuned = not args.default_allocator and tune_allocator()
    p = load_params(ROOT / "params.yaml")
    d = p.dynamics
    if args.windows:
        exact = model_module.padded_training_exact(d.history, d.hidden, d.propagation_steps, args.threads)
        t, same = windows_compare(args.windows, args.points, args.sim, args.repeats)
        print(f"{args.windows}: training step on its windows, {args.threads} threads, allocator "
              f"{'tuned' if tuned else 'glibc defaults'}: plain ({d.hidden} wide) -> training's path "
              f"({padded_width(d.hidden) if exact else d.hidden} wide): {t['plain']:.3f} -> {t['training']:.3f} s "
              f"({t['plain'] / t['training']:.2f}x, medians of {args.repeats} steps each, alternating); weights "
              f"after {args.repeats + 2} steps each {'equal bit for bit' if same else 'DIFFERENT'}")
        return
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
            print(f"{nodes} nodes: network step, the plain path ({d.hidden} wide, index_add_) -> rollouts' "
                  f"({padded_width(d.hidden)} wide, receiver order): "
                  f"{1e3 * net[one]:.1f} -> {1e3 * net[pad]:.1f} ms ({net[one] / net[pad]:.2f}x)")
        if args.train:
            exact = model_module.padded_training_exact(d.history, d.hidden, d.propagation_steps, args.threads)
            t, same = train_compare(model, g, args.repeats)
            print(f"{nodes} nodes: training step, plain ({d.hidden} wide) -> training's path "
                  f"({padded_width(d.hidden) if exact else d.hidden} wide): {1e3 * t['plain']:.1f} -> "
                  f"{1e3 * t['training']:.1f} ms ({t['plain'] / t['training']:.2f}x); "
                  f"weights after {args.repeats + 3} steps {'equal bit for bit' if same else 'DIFFERENT'}")


if __name__ == "__main__":
    main()
