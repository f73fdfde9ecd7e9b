"""What the extract_points stage does per trajectory: extraction of every frame, and the
distances of the extracted points to the simulator's particles (evaluation only)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from intphys.config import Params
from intphys.io.sim import MATERIAL_FLUID, MATERIAL_GRANULAR, MATERIAL_RIGID
from intphys.labels import FLUID, GRANULAR, cube_label, label_name
from intphys.perception.model import PixelNeRF, build_model
from intphys.perception.train import config_diff, training_config
from intphys.points.extract import ExtractSettings, Grid, extract_frame


class CheckpointError(RuntimeError):
    """A perception checkpoint that does not match the params."""


def extract_settings(p: Params, scene: str) -> ExtractSettings:
    pt = p.points
    threshold = pt.occupancy_threshold[scene][p.scale]
    settings = getattr(p.scenes, scene).settings.values()
    cube = pt.cube_threshold[p.scale] if any(getattr(s, "cubes", 0) for s in settings) else threshold
    return ExtractSettings(
        grid=Grid(tuple(pt.regions[scene]), tuple(pt.grid[scene][p.scale])),
        threshold=threshold,
        cube_threshold=cube,
        coarse_factor=pt.coarse_factor,
        # A coarse bar above a keep bar would skip blocks whose cells the fine pass keeps.
        coarse_occupancy=min(pt.coarse_occupancy, threshold, cube),
        fps_ratio=pt.fps_ratio[scene][p.scale],
        min_points=pt.min_points,
        chunk=pt.chunk,
        cube_votes=pt.cube_labels == "masks",
        cube_vote_dilation=pt.cube_vote_dilation,
    )


def load_perception(path: str | Path, p: Params, scene: str, width: int, height: int) -> PixelNeRF:
    """The trained field of a checkpoint, refused when it was trained under other params."""
    state = torch.load(path, map_location="cpu", weights_only=False)
    diff = config_diff(state["config"], training_config(p, scene, width, height))
    if diff:
        raise CheckpointError(f"{path}: trained with other values of {', '.join(diff)}; rerun train_perception")
    if state["step"] < p.perception.sizes[p.scale].steps:
        raise CheckpointError(f"{path}: training stopped at step {state['step']}; rerun train_perception")
    model = build_model(p.perception.sizes[p.scale], p.perception, scene)
    model.load_state_dict(state["model"])
    return model.eval()


def true_labels(material: np.ndarray, instance: np.ndarray) -> np.ndarray:
    """The contract label of every simulated particle: fluid, granular or cube k."""
    out = np.zeros(len(material), np.uint8)
    out[material == MATERIAL_FLUID] = FLUID
    out[material == MATERIAL_GRANULAR] = GRANULAR
    rigid = material == MATERIAL_RIGID
    out[rigid] = cube_label(0) + instance[rigid]
    return out


@torch.no_grad()
def extract_trajectory(
    model: PixelNeRF, rgb: np.ndarray, masks: np.ndarray, w2c: np.ndarray, K: np.ndarray,
    input_views: list[int], st: ExtractSettings,
) -> tuple[list[tuple[np.ndarray, np.ndarray]], dict[str, int]]:  # fmt: skip
    """Points and labels of every frame of one trajectory from its rgb (F, V, H, W, 3)
    and masks (F, V, H, W), and the summed cell counts of the tests."""
    h, w = rgb.shape[2:4]
    frames, stats = [], {"queried": 0, "occupied": 0}
    iv = list(input_views)
    for f in range(len(rgb)):
        feats = model.encode_frame(rgb[f, iv], masks[f, iv])
        pts, labels, s = extract_frame(model, feats, w2c[iv], K[iv], masks[f, iv], (w, h), st)
        frames.append((pts, labels))
        for k in stats:
            stats[k] += s[k]
    return frames, stats


@dataclass
class Distances:
    """Sums over frames of the mean nearest-neighbour distances (in particle spacings)
    per label, and the frames where a label had no extracted point."""

    e2t: dict[int, list[float]] = field(default_factory=dict)
    t2e: dict[int, list[float]] = field(default_factory=dict)
    missing: dict[int, int] = field(default_factory=dict)
    frames: dict[int, int] = field(default_factory=dict)


def frame_distances(
    pts: np.ndarray, labels: np.ndarray, truth: np.ndarray, true_lab: np.ndarray, spacing: float, acc: Distances
) -> None:  # fmt: skip
    """Add one frame: for each label of the true particles, the mean distance from each
    extracted point to the nearest true particle of that label, and back."""
    for lab in np.unique(true_lab):
        t = truth[true_lab == lab]
        e = pts[labels == lab]
        acc.frames[lab] = acc.frames.get(lab, 0) + 1
        if len(e) == 0:
            acc.missing[lab] = acc.missing.get(lab, 0) + 1
            continue
        acc.e2t.setdefault(lab, []).append(float(cKDTree(t).query(e)[0].mean()) / spacing)
        acc.t2e.setdefault(lab, []).append(float(cKDTree(e).query(t)[0].mean()) / spacing)


SHOWN_PIXELS = 10
"""A cube is shown in a frame when one input view's mask has this many of its pixels
(about a 3 x 3 blob at 64 px): fewer, and no image-based extraction can be asked to find it."""


def cube_stability(
    frames: list[tuple[np.ndarray, np.ndarray]], cubes: list[int], masks: np.ndarray | None = None
) -> dict[int, dict[str, float]]:  # fmt: skip
    """Per cube label: the coefficient of variation of its point count over the frames,
    the smallest and largest count against the median, the frames without a point, and,
    given the input views' ``masks`` (F, V, H, W), those of them where the cube is shown."""
    out = {}
    for lab in cubes:
        n = np.array([int((labels == lab).sum()) for _, labels in frames], float)
        med = float(np.median(n))
        out[lab] = {
            "count_cv": float(n.std() / n.mean()) if n.mean() > 0 else 1e9,
            "min_over_median": float(n.min() / med) if med > 0 else 0.0,
            "max_over_median": float(n.max() / med) if med > 0 else 1e9,
            "frames_without_points": int((n == 0).sum()),
        }
        if masks is not None:
            shown = ((masks == lab).sum((2, 3)) >= SHOWN_PIXELS).any(1)
            out[lab]["frames_without_points_while_shown"] = int(((n == 0) & shown).sum())
    return out


def summarise(acc: Distances) -> dict[str, dict[str, float]]:
    """Per label name: mean distances over frames (particle spacings) and missing frames."""
    out = {}
    for lab in sorted(acc.frames):
        name = label_name(int(lab))
        e2t, t2e = acc.e2t.get(lab, []), acc.t2e.get(lab, [])
        out[name] = {
            "extracted_to_true": float(np.mean(e2t)) if e2t else None,
            "true_to_extracted": float(np.mean(t2e)) if t2e else None,
            "frames": acc.frames[lab],
            "frames_without_points": acc.missing.get(lab, 0),
        }
    return out
