"""Point extraction speed: wall time per frame (encode, visual hull, coarse pass, dense
query, threshold, labels, farthest point sampling) on real frames of the render store.

- default: the trained default-scale field (models/perception/<Scene>.pt) on the default
  grid, with and without the coarse pass, and the occupied cells the coarse pass loses;
- paper: the paper's sizes, a 5 x 512 field (3 blocks per view) conditioned on all 6
  views on a 40^3 grid (70^3 for GranularPush), untrained (its weights change which cells
  are occupied, not the cost of a query), against a dense query of the whole grid; in
  float32 and with ``compute_dtype`` bfloat16 (the same weights; only where the CPU has
  bfloat16 units, which torch elsewhere emulates about 100x slower), each timed twice,
  interleaved, the better kept. An untrained field marks no block dense, so its frames
  query no fine cell; a trained one would. So the fine query is also timed on as many
  cells of the frame's visual hull as the trained default field queries of its own grid
  (its share of the grid, on the 40^3 one; 11% on FluidCubeShake), and added: the
  estimate of a trained paper-size frame. Beside it, the floor of any exact extraction:
  the encoding alone plus a query of only the cells a trained field would keep (the
  default field's occupied share of its grid), with no hull, coarse pass or sampling.
  And the floor's arithmetic: its products and convolutions counted by torch's
  ``FlopCounterMode`` over this CPU's best product rate (a (4096 x 512) @ (512 x 512)
  product, the MLP's shape), the time under which no implementation of the paper's
  model runs a frame here, however its work is scheduled.

    python benchmarks/bench_points.py [--scene FluidCubeShake] [--frames 10] [--threads 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_perception import matmul_gflops  # noqa: E402  (this folder is the script's sys.path[0])

from intphys.config import load_params  # noqa: E402
from intphys.perception.data import split_trajectories  # noqa: E402
from intphys.perception.model import PixelNeRF  # noqa: E402
from intphys.points.extract import extract_frame, in_visual_hull, query_field  # noqa: E402
from intphys.points.run import extract_settings, load_perception  # noqa: E402
from intphys.render.store import open_render, read_cameras  # noqa: E402
from intphys.runtime import native_bfloat16  # noqa: E402


def time_frames(model, rgb, masks, w2c, K, views, st, frames) -> tuple[float, list[tuple]]:
    """Median seconds per frame over ``frames`` and each frame's result."""
    times, out = [], []
    for f in frames:
        t0 = time.perf_counter()
        with torch.no_grad():
            feats = model.encode_frame(rgb[f, views], masks[f, views])
            res = extract_frame(model, feats, w2c[views], K[views], masks[f, views], rgb.shape[3:1:-1], st)
        times.append(time.perf_counter() - t0)
        out.append(res)
    return statistics.median(times), out


def counted_gflop(fn: Callable[[], object]) -> float:
    """GFLOP of the products and convolutions ``fn`` runs, by torch's own counter."""
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        fn()
    return counter.get_total_flops() / 1e9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="FluidCubeShake")
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    p = load_params(ROOT / "params.yaml")
    root = open_render(ROOT / "data" / "render" / f"{args.scene}.zarr", args.scene)
    w2c, K = read_cameras(root)
    tid = split_trajectories(root)["test"][0]
    g = root[f"trajectories/{tid}"]
    rgb, masks = g["rgb"][...], g["mask"][...]
    frames = np.linspace(0, len(rgb) - 1, args.frames).round().astype(int)
    report: dict = {"scene": args.scene, "threads": args.threads, "frames": len(frames), "trajectory": tid}

    # default scale, the trained field
    st = extract_settings(p, args.scene)
    ckpt = ROOT / "models" / "perception" / f"{args.scene}.pt"
    if ckpt.is_file():
        model = load_perception(ckpt, p, args.scene, root.attrs["width"], root.attrs["height"])
        views = list(p.perception.input_views)
        t_coarse, res_c = time_frames(model, rgb, masks, w2c, K, views, st, frames)
        t_hull, res_h = time_frames(model, rgb, masks, w2c, K, views, dataclasses.replace(st, coarse_factor=1),
                                    frames)  # fmt: skip
        full = dataclasses.replace(st, fps_ratio=1.0)
        lost = []
        for f in frames[: min(4, len(frames))]:
            a = time_frames(model, rgb, masks, w2c, K, views, full, [f])[1][0][0]
            b = time_frames(model, rgb, masks, w2c, K, views, dataclasses.replace(full, coarse_factor=1), [f])[1][0][0]
            kept = {tuple(x) for x in np.round(a, 5)}
            lost.append(1.0 - sum(tuple(x) in kept for x in np.round(b, 5)) / max(len(b), 1))
        report["default"] = {
            "grid": list(st.grid.shape),
            "model": {"width": model.width, "blocks": len(model.blocks), "views": len(views)},
            "s_per_frame_hull_and_coarse": round(t_coarse, 4),
            "s_per_frame_hull_only": round(t_hull, 4),
            "queried_per_frame": float(np.mean([r[2]["queried"] for r in res_c])),
            "queried_per_frame_hull_only": float(np.mean([r[2]["queried"] for r in res_h])),
            "occupied_per_frame": float(np.mean([r[2]["occupied"] for r in res_c])),
            "points_per_frame": float(np.mean([len(r[0]) for r in res_c])),
            "occupied_cells_lost_by_coarse_pass": round(float(np.mean(lost)), 4),
        }

    # the paper's sizes: 5 x 512, 6 views, 40^3 (70^3 for GranularPush)
    n = 70 if args.scene == "GranularPush" else 40
    st_paper = dataclasses.replace(st, grid=dataclasses.replace(st.grid, shape=(n, n, n)),
                                   fps_ratio=p.points.fps_ratio[args.scene]["paper"])  # fmt: skip
    torch.manual_seed(0)
    big = PixelNeRF(512, 5, 3, p.perception.pe_frequencies, p.perception.pe_scale).eval()
    models = {"float32": big}
    if native_bfloat16("cpu"):  # elsewhere torch emulates it, 100x slower, and compute_dtype auto never takes it
        low = PixelNeRF(512, 5, 3, p.perception.pe_frequencies, p.perception.pe_scale,
                        compute_dtype=torch.bfloat16).eval()  # fmt: skip
        low.load_state_dict(big.state_dict())
        models["bfloat16"] = low
    views = list(range(len(w2c)))
    t_frame, res_p = {k: np.inf for k in models}, []
    for _ in range(2):  # each precision twice, interleaved, the better kept
        for name, m in models.items():
            t, res = time_frames(m, rgb, masks, w2c, K, views, st_paper, frames[:3])
            t_frame[name], res_p = min(t_frame[name], t), res_p or res
    # fine cells as many as a trained field would query: the default field's share of its grid
    # and the cells it would keep (its occupied share): what any exact extraction must query at the least
    d, cells = report.get("default"), float(np.prod(st.grid.shape))
    share, kept_share = (d["queried_per_frame"] / cells, d["occupied_per_frame"] / cells) if d else (0.11, 0.05)
    pts = st_paper.grid.centres()
    hull = np.argwhere(in_visual_hull(pts, w2c, K, masks[frames[0], views]))

    def hull_cells(count: int) -> np.ndarray:  # spread over the hull, whose cells a trained field would query
        return st_paper.grid.centres(hull[np.linspace(0, len(hull) - 1, min(len(hull), count)).astype(int)])

    fine, kept = hull_cells(round(share * n**3)), hull_cells(round(kept_share * n**3))
    cams = torch.from_numpy(w2c), torch.from_numpy(K)
    feats = {}  # frame 0's features per model, from its timed encoding: the queries below share them

    def encode_s(m: PixelNeRF) -> float:
        t0 = time.perf_counter()
        with torch.no_grad():
            feats[m] = m.encode_frame(rgb[frames[0], views], masks[frames[0], views])
        return time.perf_counter() - t0

    def query_s(m: PixelNeRF, cells: np.ndarray) -> float:
        t0 = time.perf_counter()
        with torch.no_grad():
            query_field(m, feats[m], *cams, rgb.shape[3:1:-1], cells, st.chunk)
        return time.perf_counter() - t0

    t_fine, t_kept, t_enc = ({k: np.inf for k in models} for _ in range(3))
    for _ in range(2):  # interleaved, the better kept
        for name, m in models.items():
            t_enc[name] = min(t_enc[name], encode_s(m))
            t_fine[name] = min(t_fine[name], query_s(m, fine))
            t_kept[name] = min(t_kept[name], query_s(m, kept))
    paper: dict = {
        "grid": [n, n, n],
        "model": {"width": 512, "blocks": 5, "combine_block": 3, "views": len(views)},
        "queried_per_frame": float(np.mean([r[2]["queried"] for r in res_p])),
        "fine_cells_of_a_trained_field": len(fine),
        # the floor of any exact extraction: the frame encoded and every kept cell queried, nothing else
        "occupied_cells_of_a_trained_field": len(kept),
    }
    for name, m in models.items():
        k = "" if name == "float32" else f"_{name}"
        paper.update({
            f"s_per_frame_hull_and_coarse{k}": round(t_frame[name], 4),
            f"s_fine_query{k}": round(t_fine[name], 4),
            f"s_per_frame_trained_estimate{k}": round(t_frame[name] + t_fine[name], 4),
            f"s_encode{k}": round(t_enc[name], 4),
            f"s_query_of_the_occupied_cells{k}": round(t_kept[name], 4),
            f"s_per_frame_floor{k}": round(t_enc[name] + t_kept[name], 4),
            f"s_dense_query_of_the_grid{k}": round(query_s(m, pts), 3),
        })  # fmt: skip
    # the floor's arithmetic: the same encoding and kept cells, counted, over the best product rate
    gflop_encode = counted_gflop(lambda: big.encode_frame(rgb[frames[0], views], masks[frames[0], views]))
    gflop_kept = counted_gflop(lambda: query_field(big, feats[big], *cams, rgb.shape[3:1:-1], kept, st.chunk))
    paper.update({"gflop_encode": round(gflop_encode, 2), "gflop_query_of_the_occupied_cells": round(gflop_kept, 2)})
    for name in models:
        rate = matmul_gflops(5, getattr(torch, name))
        k = "" if name == "float32" else f"_{name}"
        paper[f"product_gflops{k}"] = round(rate, 1)
        paper[f"s_per_frame_floor_at_the_product_rate{k}"] = round((gflop_encode + gflop_kept) / rate, 4)
    if "bfloat16" not in models:
        paper["bfloat16"] = "not timed: this CPU has no bfloat16 units (torch emulates them, about 100x slower)"
    report["paper"] = paper
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
