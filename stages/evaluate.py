"""Stage evaluate: the paper's Table 1, dynamics figure, spacing-loss ablation and
wider-pusher test from the metrics and curves of the training stages; writes
reports/results.md with PNG curves and comparison GIFs (truth | ours | NeRF-dy), and the
tables as metrics/evaluate.json."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from intphys.cli import (  # noqa: E402
    load_or_exit,
    open_input_or_exit,
    read_json_or_exit,
    setup_logging,
    write_json,
    write_text_atomic,
)
from intphys.config import SCENES  # noqa: E402
from intphys.io.sim import open_sim  # noqa: E402
from intphys.points.run import true_labels  # noqa: E402
from intphys.points.store import open_points, read_points  # noqa: E402
from intphys.render.store import open_render, read_cameras  # noqa: E402
from intphys.report import (  # noqa: E402
    SPLIT_NAMES,
    SPLITS,
    ablation_table,
    claims,
    comparison_gif,
    paired_table,
    plot_curves,
    read_curves,
    render_report,
    rollout_table,
    table1,
    wide_table,
)

log = logging.getLogger("evaluate")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--root", default=".", help="the folder holding data/, metrics/ and plots/")
    ap.add_argument("--report", required=True, help="reports/results.md (its figures go beside it)")
    ap.add_argument("--metrics", required=True, help="metrics JSON of the tables")
    args = ap.parse_args(argv)
    setup_logging()
    p = load_or_exit(args.params)
    root = Path(args.root)
    m = root / "metrics"
    perception = {s: read_json_or_exit(m / "perception" / f"{s}.json") for s in SCENES}
    baselines = {s: read_json_or_exit(m / "baselines" / f"{s}.json") for s in SCENES}
    dynamics = {s: read_json_or_exit(m / "dynamics" / f"{s}.json") for s in SCENES}
    ablation = read_json_or_exit(m / "ablation" / "GranularPush_no_spacing.json")
    wide_m = read_json_or_exit(m / "wide_pusher.json")
    stores = {}
    for s in SCENES:  # checked before any work
        stores[s] = (open_input_or_exit(open_sim, root / "data" / "sim" / f"{s}.zarr", s, p.scale, "simulate"),
                     open_input_or_exit(open_render, root / "data" / "render" / f"{s}.zarr", s, p.scale, "render"),
                     open_input_or_exit(open_points, root / "data" / "rollouts" / f"{s}.zarr", s, p.scale,
                                        "train_dynamics"),
                     open_input_or_exit(open_points, root / "data" / "baselines" / f"{s}.zarr", s, p.scale,
                                        "train_baselines"))  # fmt: skip

    t1 = table1({s: v for s, v in perception.items()}, baselines)
    roll = rollout_table(dynamics, baselines)
    abl = ablation_table(dynamics["GranularPush"], ablation)
    wide = wide_table(wide_m)
    ok = claims(t1, roll, abl, wide)
    paired = paired_table(dynamics, baselines, ablation, wide_m)

    report = Path(args.report)
    fig_dir = report.parent / "figures"
    figures = []
    plots = root / "plots"
    for s in SCENES:
        panels = []
        for x in SPLITS:
            ours = read_curves(plots / "dynamics" / s / f"chamfer_{x}.csv")
            nd = read_curves(plots / "baselines" / s / f"chamfer_{x}.csv")
            panels.append((f"{s} {SPLIT_NAMES[x]}", {"ours": ours["model_truth"], "NeRF-dy": nd["nerfdy_truth"],
                                                     "static": ours["static_truth"],
                                                     "follow_shape": ours["follow_shape_truth"]}))  # fmt: skip
        path = fig_dir / f"chamfer_{s}.png"
        plot_curves(path, f"{s}: rollout Chamfer to the simulator's particles", panels, "L_c (units²)")
        figures.append(path)
    panels = []
    for x in SPLITS:
        full = read_curves(plots / "dynamics" / "GranularPush" / f"chamfer_{x}.csv")
        without = read_curves(plots / "ablation" / "GranularPush_no_spacing" / f"chamfer_{x}.csv")
        panels.append((f"GranularPush {SPLIT_NAMES[x]}", {"with spacing loss": full["model_truth"],
                                                          "without": without["model_truth"]}))  # fmt: skip
    path = fig_dir / "ablation_spacing_GranularPush.png"
    plot_curves(path, "Spacing-loss ablation", panels, "L_c (units²)")
    figures.append(path)
    panels = []
    for w in wide:
        c = read_curves(plots / "wide_pusher" / f"chamfer_{w}.csv")
        panels.append((f"pusher {w[1:]}x", {"ours": c["model_truth"], "static": c["static_truth"],
                                            "follow_shape": c["follow_shape_truth"]}))  # fmt: skip
    path = fig_dir / "wide_pusher.png"
    plot_curves(path, "GranularPush with wider pushers", panels, "L_c (units²)")
    figures.append(path)

    k = p.evaluate.gif_trajectory
    for s in SCENES:
        sim, render, ours, nerfdy = stores[s]
        w2c, K = read_cameras(render)
        for x, split in (("ind", "test"), ("ood", "extrapolate")):
            ids = sorted(t for t in ours["trajectories"].group_keys()
                         if ours[f"trajectories/{t}"].attrs["split"] == split)  # fmt: skip
            if not ids:
                continue
            tid = ids[min(k, len(ids) - 1)]
            g = sim[f"trajectories/{tid}"]
            truth = (g["particles/position"][...], true_labels(g["particles/material"][...],
                                                              g["particles/instance"][...]))  # fmt: skip
            path = fig_dir / f"compare_{s}_{x}.gif"
            comparison_gif(path, truth, read_points(ours, tid), read_points(nerfdy, tid), w2c[0], K[0],
                           render.attrs["width"], p.evaluate.gif_fps)  # fmt: skip
            figures.append(path)

    rel = [os.path.relpath(f, report.parent) for f in figures]
    text = render_report(p, t1, roll, abl, wide, ok, baselines, rel, paired)
    write_text_atomic(report, text)
    write_json(args.metrics, {"table1": t1, "rollout": roll, "ablation": abl, "wide_pusher": wide, "claims": ok,
                              "paired": paired})  # fmt: skip
    log.info("Table 1 holds in all cells: %s; rollouts beat NeRF-dy in all cells: %s -> %s", ok["table1_all"],
             ok["rollout_all"], report)  # fmt: skip


if __name__ == "__main__":
    main()
