"""The evaluate stage's work: the paper's Table 1, its dynamics figure, the spacing-loss
ablation and the wider-pusher test, gathered from the metrics and curves the training
stages wrote, checked against the paper's claims, and written as ``reports/results.md``
with PNG curves and comparison GIFs."""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path

import numpy as np

from intphys.config import SCENES, Params
from intphys.metrics.paired import compare

SPLITS = ("ind", "ood")
SPLIT_NAMES = {"ind": "InD", "ood": "OoD"}


def read_curves(path: str | Path) -> dict[str, np.ndarray]:
    """A curves CSV (step, then one column per series; "" for no value) -> arrays, NaN for ""."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    head, body = rows[0], rows[1:]
    return {h: np.array([float(r[i]) if r[i] != "" else np.nan for r in body]) for i, h in enumerate(head)}


def _get(d: dict, *keys: str) -> float | None:
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return None if d is None else float(d)


def table1(perception: dict[str, dict], baselines: dict[str, dict]) -> dict:
    """{scene: {split: {model: {mse, ssim}}}} for ours, NeRF-dy, AE and the mean image."""
    out: dict = {}
    for scene in SCENES:
        for split in SPLITS:
            ours, base = perception[scene].get(split, {}), baselines[scene]
            cell = {
                "ours": {"mse": _get(ours, "mse"), "ssim": _get(ours, "ssim")},
                "nerfdy": {"mse": _get(base, "nerfdy", split, "mse"), "ssim": _get(base, "nerfdy", split, "ssim")},
                "ae": {"mse": _get(base, "ae", split, "mse"), "ssim": _get(base, "ae", split, "ssim")},
                "mean_image": {"mse": _get(ours, "mean_image_mse"), "ssim": _get(ours, "mean_image_ssim")},
            }
            out.setdefault(scene, {})[split] = cell
    return out


def nerfdy_rollout(baselines: dict[str, dict], scene: str, split: str) -> dict:
    """NeRF-dy's rollout summary of a scene's split in the baselines' metrics ({} when absent)."""
    return baselines[scene].get("nerfdy", {}).get(split, {}).get("rollout", {})


def by_width(wide: dict) -> list[tuple[str, dict]]:
    """The wider pusher's runs ("w1", "w2", "w5", ...) in order of their width factor."""
    return sorted(wide.items(), key=lambda kv: float(kv[0][1:]))


def rollout_table(dynamics: dict[str, dict], baselines: dict[str, dict]) -> dict:
    """{scene: {split: {predictor: {truth, extracted, steps}}}}: horizon-mean Chamfer of
    ours, NeRF-dy and the trivial predictors, and how many steps had a value (a rollout
    that decodes to no points of an object has none there)."""
    out: dict = {}
    for scene in SCENES:
        for split in SPLITS:
            d, b = dynamics[scene].get(split, {}), nerfdy_rollout(baselines, scene, split)
            cell = {}
            for name, src, key in (("ours", d, "model"), ("nerfdy", b, "nerfdy"), ("static", d, "static"),
                                   ("follow_shape", d, "follow_shape")):  # fmt: skip
                cell[name] = {"truth": _get(src, key, "truth", "chamfer_mean"),
                              "extracted": _get(src, key, "extracted", "chamfer_mean"),
                              "steps": int(_get(src, key, "truth", "steps_with_value") or 0)}  # fmt: skip
            out.setdefault(scene, {})[split] = cell
    return out


def lower(a: float | None, b: float | None) -> bool:
    """a beats b on a lower-is-better metric; a missing value never wins, and beats nothing."""
    if a is None or not math.isfinite(a):
        return False
    return b is None or not math.isfinite(b) or a < b


def higher(a: float | None, b: float | None) -> bool:
    return lower(None if a is None else -a, None if b is None else -b)


def claims(t1: dict, roll: dict, ablation: dict | None, wide: dict | None) -> dict:
    """The paper's claims on our data: per cell whether it holds, and overall."""
    out: dict = {"table1": {}, "rollout": {}}
    for scene in SCENES:
        for split in SPLITS:
            c, r = t1[scene][split], roll[scene][split]
            out["table1"][f"{scene}/{split}"] = {
                "mse_beats_both": all(lower(c["ours"]["mse"], c[b]["mse"]) for b in ("nerfdy", "ae")),
                "ssim_beats_both": all(higher(c["ours"]["ssim"], c[b]["ssim"]) for b in ("nerfdy", "ae")),
            }
            # NeRF-dy decoding nothing on some steps is a failure there, not a free pass
            fewer = r["nerfdy"]["steps"] < r["ours"]["steps"]
            out["rollout"][f"{scene}/{split}"] = {
                "beats_nerfdy": r["ours"]["steps"] > 0 and (fewer or lower(r["ours"]["truth"], r["nerfdy"]["truth"])),
                "beats_trivial": lower(r["ours"]["truth"], r["static"]["truth"])
                and lower(r["ours"]["truth"], r["follow_shape"]["truth"]),
            }
    # "the performance gap is exaggerated in extrapolate settings": NeRF-dy's MSE over ours, OoD against InD
    ratios = {s: [_ratio(t1[s][x]["nerfdy"]["mse"], t1[s][x]["ours"]["mse"]) for x in SPLITS] for s in SCENES}
    out["mse_ratio_nerfdy_over_ours"] = ratios
    out["gap_grows_ood"] = {s: None not in r and r[1] > r[0] for s, r in ratios.items()}
    t = out["table1"].values()
    out["table1_all"] = all(v["mse_beats_both"] and v["ssim_beats_both"] for v in t)
    out["rollout_all"] = all(v["beats_nerfdy"] for v in out["rollout"].values())
    if ablation is not None:
        out["spacing_loss_helps"] = {split: lower(ablation["with"][split], ablation["without"][split])
                                     for split in SPLITS}  # fmt: skip
    if wide is not None:
        out["wide_pusher_beats_trivial"] = {w: lower(v["model"], v["static"]) and lower(v["model"], v["follow_shape"])
                                            for w, v in wide.items()}  # fmt: skip
    return out


def paired_table(dynamics: dict[str, dict], baselines: dict[str, dict], ablation: dict | None,
                 wide: dict | None) -> dict:  # fmt: skip
    """Paired comparisons (``intphys.metrics.paired.compare``: the ratio of the mean
    horizon Chamfer to the particles over the trajectories both rolled out, its 95%
    bootstrap interval and the trajectories won): per scene and split ours against
    static, follow_shape and NeRF-dy; GranularPush with the spacing loss against
    without; per pusher width ours against the trivial predictors."""
    out: dict = {"rollout": {}}
    for scene in SCENES:
        for split in SPLITS:
            d, b = dynamics[scene].get(split, {}), nerfdy_rollout(baselines, scene, split)
            out["rollout"][f"{scene}/{split}"] = {
                "static": compare(d, "model", d, "static"),
                "follow_shape": compare(d, "model", d, "follow_shape"),
                "nerfdy": compare(d, "model", b, "nerfdy"),
            }
    if ablation is not None:
        out["ablation"] = {split: compare(dynamics["GranularPush"].get(split, {}), "model", ablation.get(split, {}),
                                          "model") for split in SPLITS}  # fmt: skip
    if wide is not None:
        out["wide_pusher"] = {w: {k: compare(v, "model", v, k) for k in ("static", "follow_shape")}
                              for w, v in by_width(wide)}  # fmt: skip
    return out


def sure(c: dict | None) -> bool | None:
    """Whether a paired comparison's whole 95% interval lies below 1 (None: no interval)."""
    return None if c is None or c["high"] is None else c["high"] < 1.0


def _ratio(a: float | None, b: float | None) -> float | None:
    return a / b if a is not None and b and math.isfinite(a) and math.isfinite(b) else None


def ablation_table(full: dict, without: dict) -> dict:
    """Horizon-mean Chamfer to the particles of GranularPush's model with and without the spacing loss."""
    return {
        "with": {s: _get(full, s, "model", "truth", "chamfer_mean") for s in SPLITS},
        "without": {s: _get(without, s, "model", "truth", "chamfer_mean") for s in SPLITS},
    }


def wide_table(wide: dict) -> dict:
    """Per pusher width: horizon-mean Chamfer to the particles of the model and the trivial predictors."""
    return {
        w: {"width": v.get("pusher_width"), **{k: _get(v, k, "truth", "chamfer_mean")
                                               for k in ("model", "static", "follow_shape")}}  # fmt: skip
        for w, v in by_width(wide)
    }


# --- figures ---------------------------------------------------------------------------
def _save(fig, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}.png")
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)


def plot_curves(path: Path, title: str, panels: list[tuple[str, dict[str, np.ndarray]]], ylabel: str,
                log: bool = False) -> None:  # fmt: skip
    """One panel per (name, {label: curve}), curves against the rollout step (``log``: on
    a log axis, for curves an order of magnitude apart)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), 3.4), squeeze=False)
    for ax, (name, series) in zip(axes[0], panels, strict=True):
        for label, y in series.items():
            ax.plot(np.arange(1, len(y) + 1), y, label=label)
        ax.set_title(name)
        ax.set_xlabel("rollout step")
        ax.set_ylabel(ylabel)
        if log:
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def comparison_gif(path: Path, truth: tuple[np.ndarray, np.ndarray], ours: list, nerfdy: list, w2c: np.ndarray,
                   K: np.ndarray, size: int, fps: float, scale: int = 4) -> None:  # fmt: skip
    """Per frame: the simulator's particles | ours | NeRF-dy, seen by one camera."""
    import cv2
    import imageio.v3 as iio

    from intphys.points.plots import draw_points
    from intphys.render.run import _atomic_image

    positions, labels = truth
    frames = []
    for f in range(len(positions)):
        row = []
        for name, (pts, lab) in (("truth", (positions[f], labels)), ("ours", ours[f]), ("NeRF-dy", nerfdy[f])):
            img = draw_points(pts, lab, w2c, K, size, scale)
            cv2.putText(img, name, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
            row += [img, np.full((size * scale, 4, 3), 160, np.uint8)]
        frames.append(np.concatenate(row[:-1], 1))
    _atomic_image(path, lambda t: iio.imwrite(t, np.stack(frames), extension=".gif", duration=1000.0 / fps, loop=0))


# --- the report ------------------------------------------------------------------------
def _fmt(v: float | None, digits: int = 3) -> str:
    return "—" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def _bold_best(values: list[float | None], digits: int, low: bool) -> list[str]:
    finite = [v for v in values if v is not None and math.isfinite(v)]
    best = (min(finite) if low else max(finite)) if finite else None
    return [f"**{_fmt(v, digits)}**" if v is not None and v == best else _fmt(v, digits) for v in values]


def paired_cell(c: dict | None) -> str:
    """A paired comparison as "ratio [low, high], wins/trajectories"; "—" without one."""
    if c is None or c["ratio"] is None:
        return "—"
    return f"{c['ratio']:.3f} [{c['low']:.3f}, {c['high']:.3f}], {c['wins']}/{c['trajectories']}"


def paired_text(paired: dict) -> list[str]:
    """The report's section on how sure each rollout comparison is."""
    L = ["", "## How sure the rollout comparisons are", "",
         "Each entry pairs two predictors trajectory by trajectory, on the Chamfer distance to the particles: the "
         "ratio of their mean horizon Chamfer over the test trajectories (below 1: the first is lower), its 95% "
         "percentile bootstrap interval (10,000 draws of the trajectories with replacement, each pair kept together) "
         "and the trajectories the first wins. An interval that holds 1 means these trajectories do not say which "
         "of the two is lower.", "",
         "| scene | split | ours / static | ours / follow_shape | ours / NeRF-dy |",
         "|---|---|---|---|---|"]  # fmt: skip
    for cell, c in paired["rollout"].items():
        scene, split = cell.split("/")
        L.append(f"| {scene} | {SPLIT_NAMES[split]} | {paired_cell(c['static'])} | {paired_cell(c['follow_shape'])} | "
                 f"{paired_cell(c['nerfdy'])} |")  # fmt: skip
    if paired.get("ablation") is not None:
        L += ["", "| GranularPush | with the spacing loss / without |", "|---|---|"]
        L += [f"| {SPLIT_NAMES[x]} | {paired_cell(paired['ablation'][x])} |" for x in SPLITS]
    if paired.get("wide_pusher") is not None:
        L += ["", "| pusher | ours / static | ours / follow_shape |", "|---|---|---|"]
        L += [f"| {w[1:]}x | {paired_cell(v['static'])} | {paired_cell(v['follow_shape'])} |"
              for w, v in paired["wide_pusher"].items()]  # fmt: skip
    return L


def auto_note(p: Params, key: str) -> str:
    """``: auto, as resolved here`` where ``load_params`` resolved from ``auto`` a key of
    this scale starting with ``key``; else nothing."""
    resolved = any(r.startswith(key) for r in p.resolved_here())
    return ": `auto`, resolved on this machine (`intphys.runtime.native_bfloat16`)" if resolved else ""


def render_report(p: Params, t1: dict, roll: dict, abl: dict | None, wide: dict | None, ok: dict,
                  baseline_train: dict, figures: list[str], paired: dict | None = None) -> str:  # fmt: skip
    """reports/results.md: the tables from the metrics, the figures, the claims."""
    size, bsize = p.perception.sizes[p.scale], p.baselines.sizes[p.scale]
    dsize = p.dynamics.sizes[p.scale]
    weights = {s: p.dynamics.centroid_weight[s][p.scale] for s in SCENES}
    centroid = ", ".join(f"weighted {w:g} on {s}" for s, w in weights.items() if w > 0)
    turns = {s: p.dynamics.frame_average[s][p.scale] for s in SCENES}
    averaged = ", ".join(f"over {k} turns on {s}" for s, k in turns.items() if k > 1)
    based = ", ".join(s for s in SCENES if p.dynamics.base_motion[s][p.scale] != "none")
    meaned = ", ".join(s for s in SCENES if p.dynamics.spacing_reduction[s][p.scale] == "mean")
    low = ", ".join(s for s in SCENES if p.dynamics.rollout_dtype[s][p.scale] != "float32")
    walled = ", ".join(s for s in SCENES if p.dynamics.shape_walls[s])
    cube_source = "the input views' masks' vote" if p.points.cube_labels == "masks" else "the field's label head"
    L = [
        "# Results",
        "",
        f"Written by the `evaluate` stage from the metrics of this run: scale **{p.scale}**, seed {p.seed}, "
        f"params from `{p.source}`. Every number below is read from `metrics/`; `dvc metrics show` lists them.",
        "",
        f"- Perception (ours): {size.steps} steps of {size.batch_frames} frames x {size.rays_per_frame} rays x "
        f"{size.samples_per_ray} samples, width {size.width}, {size.blocks} blocks, in {size.compute_dtype} "
        f"(`perception.sizes.{p.scale}.compute_dtype`{auto_note(p, f'perception.sizes.{p.scale}.compute_dtype')}).",
        f"- Baselines: the same {bsize.steps} representation steps of {bsize.batch_frames} frames (NeRF-dy: "
        f"{bsize.rays_per_frame} rays x {bsize.samples_per_ray} samples per frame, width {bsize.nerf_width}, "
        f"{bsize.nerf_blocks} blocks; the AE decodes whole target views), then {bsize.dynamics_steps} steps of the "
        f"latent dynamics ({bsize.dynamics_rollout_steps}-step rollouts); latent size {bsize.latent}; in "
        f"{size.compute_dtype}, as ours.",
        f"- Points: which cube a cube cell belongs to, from {cube_source} (`points.cube_labels: "
        f"{p.points.cube_labels}`).",
        f"- Dynamics (ours): epochs {dict(dsize.epochs)}, batch {dsize.batch_size}, Adam from "
        f"{', '.join(f'{v:g} on {s}' for s, v in dsize.learning_rate.items())}, "
        f"{p.dynamics.rollout_steps}-step training rollouts, windows turned about the vertical axis on "
        f"{', '.join(s for s in SCENES if p.dynamics.rotation_augment[s]) or 'no scene'}; the centroid term "
        f"{centroid or 'on no scene (the paper loss)'}; the spacing loss divided by each object's point count on "
        f"{meaned or 'no scene'}, summed elsewhere (the paper's; `dynamics.spacing_reduction`); rollout steps "
        f"averaged about the vertical axis "
        f"{averaged or 'on no scene'}; each object point moved with its nearest shape point and corrected by the "
        f"network on {based or 'no scene'} (`dynamics.base_motion`); rollout products in bfloat16 on "
        f"{low or 'no scene'} (`dynamics.rollout_dtype`{auto_note(p, 'dynamics.rollout_dtype.')}; training in "
        f"float32); rollout points {'held inside' if p.dynamics.domain_clamp else 'not held inside'} the "
        f"simulation box (`dynamics.domain_clamp`)"
        f"{f'; kept off the walls of the shapes on {walled} (`dynamics.shape_walls`)' if walled else ''}.",
        "",
        "## Table 1: held-out-view reconstruction",
        "",
        "MSE on 0-255 pixel values (lower is better) and SSIM (higher is better) of the views not given as inputs, "
        "over the same test frames for every model; the mean training image of each view for scale.",
        "",
        "| metric | model | " + " | ".join(f"{s} {SPLIT_NAMES[x]}" for s in SCENES for x in SPLITS) + " |",
        "|---|---|" + "---|" * (2 * len(SCENES)),
    ]
    for metric, digits, low in (("mse", 1, True), ("ssim", 3, False)):
        cols = [[t1[s][x][m][metric] for m in ("ae", "nerfdy", "ours")] for s in SCENES for x in SPLITS]
        marked = [_bold_best(c, digits, low) for c in cols]
        for i, name in enumerate(("AE", "NeRF-dy", "Ours")):
            L.append(f"| {metric.upper()} | {name} | " + " | ".join(col[i] for col in marked) + " |")
        mean_vals = [_fmt(t1[s][x]["mean_image"][metric], digits) for s in SCENES for x in SPLITS]
        L.append(f"| {metric.upper()} | mean image | " + " | ".join(mean_vals) + " |")
    L += ["", "## Rollouts: Chamfer distance to the simulator's particles", "",
          "Horizon mean of L_c (scene units², lower is better) of open-loop rollouts over each test trajectory, from "
          "the first frame with extracted points, the shapes at their known states. NeRF-dy's latent is decoded to "
          "points by our grid sampling; `steps` counts the (trajectory, step) pairs with a value: a rollout that "
          "decodes to no points has none.", "",
          "| scene | split | ours | NeRF-dy | static | follow_shape | steps (ours / NeRF-dy) |",
          "|---|---|---|---|---|---|---|"]  # fmt: skip
    for s in SCENES:
        for x in SPLITS:
            r = roll[s][x]
            vals = _bold_best([r[k]["truth"] for k in ("ours", "nerfdy", "static", "follow_shape")], 3, True)
            L.append(f"| {s} | {SPLIT_NAMES[x]} | " + " | ".join(vals) + f" | {r['ours']['steps']} / "
                     f"{r['nerfdy']['steps']} |")  # fmt: skip
    if abl is not None:
        d = p.dynamics
        form = ("summed over each object's points (the paper's L_s)"
                if d.spacing_reduction["GranularPush"][p.scale] == "sum" else
                "divided by each object's point count (the Chamfer's scale)")  # fmt: skip
        L += ["", "## Ablation: the spacing loss (GranularPush)", "",
              f"The loss as trained: sigma {d.spacing_weight:g} x L_s, d_min "
              f"{d.spacing_d_min['GranularPush'][p.scale]:g}, {form} (`dynamics.spacing_reduction`).", "",
              "| split | with the spacing loss | without |", "|---|---|---|"]  # fmt: skip
        for x in SPLITS:
            vals = _bold_best([abl["with"][x], abl["without"][x]], 4, True)
            L.append(f"| {SPLIT_NAMES[x]} | {vals[0]} | {vals[1]} |")
    if wide is not None:
        L += ["", "## Wider pusher (GranularPush, model trained on the normal width)", "",
              "| pusher | width (units) | ours | static | follow_shape |", "|---|---|---|---|---|"]  # fmt: skip
        for w, v in wide.items():
            vals = _bold_best([v["model"], v["static"], v["follow_shape"]], 4, True)
            L.append(f"| {w[1:]}x | {_fmt(v['width'], 2)} | " + " | ".join(vals) + " |")
    if paired is not None:
        L += paired_text(paired)
    L += ["", "## The paper's claims on this data", ""]
    L += claims_text(t1, roll, abl, wide, ok, paired)
    L += ["", "## Baselines' training", "", "| scene | model | steps | training seconds (all runs) |",
          "|---|---|---|---|"]  # fmt: skip
    for s in SCENES:
        for m, name in (("nerfdy", "NeRF-dy"), ("ae", "AE")):
            tr = baseline_train.get(s, {}).get(m, {}).get("train", {})
            sec = tr.get("seconds")  # None: resumed from a checkpoint older than the count
            L.append(f"| {s} | {name} | {tr.get('steps', '—')} | {'—' if sec is None else sec} |")
    L += ["", "## Figures", ""] + [f"![{Path(f).stem}]({f})" for f in figures] + [""]
    return "\n".join(L)


def claims_text(t1: dict, roll: dict, abl: dict | None, wide: dict | None, ok: dict,
                paired: dict | None = None) -> list[str]:  # fmt: skip
    def cells(d: dict, key: str) -> str:
        good = [c for c, v in d.items() if v[key]]
        bad = [c for c, v in d.items() if not v[key]]
        return f"holds in {len(good)} of {len(d)} cells" + (f"; not in {', '.join(bad)}" if bad else "")

    def sure_in(against: tuple[str, ...]) -> str:  # the cells whose intervals lie below 1 against every one named
        if paired is None:
            return ""
        d = paired["rollout"]
        good = [c for c, v in d.items() if all(sure(v[k]) for k in against)]
        bad = [c for c, v in d.items() if c not in good]
        return (f"; its 95% interval lies below 1 in {len(good)} of {len(d)} cells"
                + (f" (not in {', '.join(bad)})" if bad else ""))  # fmt: skip

    out = [
        "- *Ours reconstructs held-out views better than AE and NeRF-dy* (MSE): "
        f"{cells(ok['table1'], 'mse_beats_both')}.",
        f"- Same, SSIM: {cells(ok['table1'], 'ssim_beats_both')}.",
        f"- *Ours beats NeRF-dy on long open-loop rollouts* (Chamfer to the particles): "
        f"{cells(ok['rollout'], 'beats_nerfdy')}{sure_in(('nerfdy',))}.",
        f"- *Ours beats the trivial predictors* (issue 6's target): {cells(ok['rollout'], 'beats_trivial')}"
        f"{sure_in(('static', 'follow_shape'))}.",
    ]
    gaps = [f"{s} {_fmt(r[0], 2)}x InD, {_fmt(r[1], 2)}x OoD" for s, r in ok["mse_ratio_nerfdy_over_ours"].items()]
    grows = [s for s, v in ok["gap_grows_ood"].items() if v]
    out.append(f"- *The gap grows out of distribution* (NeRF-dy's MSE over ours): {'; '.join(gaps)}; it grows in "
               f"{len(grows)} of {len(gaps)} scenes" + (f" ({', '.join(grows)})." if grows else "."))
    if abl is not None:
        parts = [f"{SPLIT_NAMES[x]} {_fmt(abl['with'][x], 4)} with, {_fmt(abl['without'][x], 4)} without"
                 for x in SPLITS]  # fmt: skip
        held = [SPLIT_NAMES[x] for x in SPLITS if ok["spacing_loss_helps"][x]]
        intervals = ""
        if paired is not None and paired.get("ablation") is not None:
            shown = [f"{SPLIT_NAMES[x]} {paired_cell(paired['ablation'][x])}" for x in SPLITS]
            intervals = f" (with over without, paired: {'; '.join(shown)})"
        out.append(f"- *The spacing loss helps, more so OoD*: {'; '.join(parts)}; it helps in "
                   f"{', '.join(held) if held else 'neither split'}{intervals}.")  # fmt: skip
    if wide is not None:
        held = [w for w, v in ok["wide_pusher_beats_trivial"].items() if v]
        lost = [w for w in wide if w not in held]

        def names(ws: list[str]) -> str:
            return ", ".join(w[1:] + "x" for w in ws)

        out.append(f"- *Reasonable predictions with a wider pusher*: the model beats both trivial predictors at "
                   f"{len(held)} of {len(wide)} widths" + (f" ({names(held)})" if held else "")
                   + (f"; not at {names(lost)}." if lost else "."))  # fmt: skip
    return out


# --- the correspondence upper bound ---------------------------------------------------
UPPER_ROWS = (("ours", "ours: extracted points, no correspondence"),
              ("upper", "upper bound: the particles, tracked"),
              ("static_points", "static, from the extracted points"),
              ("static_particles", "static, from the particles"))  # fmt: skip


def upper_bound_table(ours: dict, upper: dict) -> dict:
    """Per split, the horizon-mean Chamfer to the particles of ours (``metrics/dynamics``)
    and of the upper bound (``metrics/upper_bound``, trained on the tracked particles),
    each beside "nothing moves" from its own start, and the two paired trajectory by
    trajectory (ours over the upper bound: how much the missing correspondence and
    perception cost)."""
    out: dict = {}
    for x in SPLITS:
        a, b = ours.get(x, {}), upper.get(x, {})
        out[x] = {"ours": _get(a, "model", "truth", "chamfer_mean"), "upper": _get(b, "model", "truth", "chamfer_mean"),
                  "static_points": _get(a, "static", "truth", "chamfer_mean"),
                  "static_particles": _get(b, "static", "truth", "chamfer_mean"),
                  "ours_over_upper": compare(a, "model", b, "model")}  # fmt: skip
    return out


def upper_bound_report(scene: str, p: Params, table: dict, figure: str) -> str:
    """reports/upper_bound/<Scene>.md: ours against the correspondence upper bound
    (``upper_bound_table``), the curves' PNG named ``figure``."""
    d = p.dynamics
    history = (f"their own past displacements as history (`dynamics.particle_history: tracked`, DPI-Net's), "
               f"trained with GNS's noise of std {d.particle_noise[p.scale]:g}"
               if d.particle_history[p.scale] == "tracked" else
               "no history, as ours (`dynamics.particle_history: none`)")  # fmt: skip
    L = [f"# {scene}: ours against the correspondence upper bound", "",
         f"Written by `upper_bound_report@{scene}` from `metrics/dynamics/{scene}.json` (ours, the paper's setting: "
         f"the extracted points, Chamfer and spacing losses, no correspondence) and `metrics/upper_bound/{scene}.json`"
         f" (DPI-Net's setting: the simulator's particles, subsampled per object by farthest point sampling on the "
         f"first frame to the mean extracted count and tracked, {history}, an MSE loss); scale **{p.scale}**, "
         f"seed {p.seed}, "
         f"params from `{p.source}`, the same dynamics params otherwise. The upper bound starts from the true "
         "particles and so also has a perfect perception. Horizon-mean Chamfer distance L_c to the simulator's "
         "particles (scene units², lower is better) over the same test trajectories.", "",
         "| split | " + " | ".join(name for _, name in UPPER_ROWS) + " | ours / upper bound, paired |",
         "|---|" + "---|" * (len(UPPER_ROWS) + 1)]  # fmt: skip
    for x in SPLITS:
        r = table[x]
        L.append(f"| {SPLIT_NAMES[x]} | " + " | ".join(_fmt(r[k], 4) for k, _ in UPPER_ROWS)
                 + f" | {paired_cell(r['ours_over_upper'])} |")  # fmt: skip
    L += ["", "The paired column: the ratio of the two means, its 95% bootstrap interval over the trajectories and "
          "the trajectories on which ours is lower.", "", f"![chamfer]({figure})", ""]  # fmt: skip
    return "\n".join(L)
