"""The tiny pipeline through `dvc repro`, and dvc.yaml's view of the code."""

from __future__ import annotations

import ast
import json
from pathlib import Path

import numpy as np
from ruamel.yaml import YAML

from intphys.config import SCENES
from intphys.io.stores import open_store

from .conftest import REPO, dvc

# the stages that exist so far, in pipeline order
STAGES = ["simulate", "render", "train_perception", "extract_points", "train_dynamics", "train_baselines"]
# single stages: their script
SINGLE = {"train_dynamics_ablation": "train_dynamics", "wide_pusher": "wide_pusher", "evaluate": "evaluate"}
# per-scene stages of another script, generated for the scenes a params list names (none by default)
OPTIONAL = {"train_upper_bound": "train_dynamics", "upper_bound_report": "upper_bound"}


def intphys_imports(path: Path, seen: set[Path] | None = None) -> set[Path]:
    """Files of intphys that a script imports, transitively."""
    seen = set() if seen is None else seen
    for node in ast.walk(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module]
        for name in names:
            if name.split(".")[0] != "intphys":
                continue
            parts = name.split(".")
            for k in range(1, len(parts) + 1):  # a package import runs its __init__ too
                base = REPO.joinpath(*parts[:k])
                f = base / "__init__.py" if base.is_dir() else base.with_suffix(".py")
                if f.exists() and f not in seen:
                    seen.add(f)
                    intphys_imports(f, seen)
    return seen


def test_stage_deps_cover_their_imports():
    dvc = YAML(typ="safe").load((REPO / "dvc.yaml").read_text())
    for stage in STAGES:
        deps = [REPO / d for d in dvc["stages"][stage]["do"]["deps"]]
        script = REPO / "stages" / f"{stage}.py"
        assert script in deps
        for f in intphys_imports(script):
            assert any(f == d or d in f.parents for d in deps), f"{stage}: deps miss {f.relative_to(REPO)}"
    for stage, name in [*SINGLE.items(), *OPTIONAL.items()]:
        entry = dvc["stages"][stage]
        deps = [REPO / d.replace("${item}", "FluidPour") for d in entry.get("do", entry)["deps"]]
        script = REPO / "stages" / f"{name}.py"
        assert script in deps
        for f in intphys_imports(script):
            assert any(f == d or d in f.parents for d in deps), f"{stage}: deps miss {f.relative_to(REPO)}"


def test_tiny_pipeline_reproduces_every_stage(tiny_repo):
    for scene in SCENES:
        root = open_store(tiny_repo / "data" / "sim" / f"{scene}.zarr", scene)
        assert root.attrs["scale"] == "tiny"
        m = json.loads((tiny_repo / "metrics" / "simulate" / f"{scene}.json").read_text())
        assert m["summary"]["non_finite"] == 0 and m["summary"]["max_particles_in_walls"] == 0
        render = open_store(tiny_repo / "data" / "render" / f"{scene}.zarr", scene)
        assert render.attrs["scale"] == "tiny" and render.attrs["views"] == 6
        assert json.loads((tiny_repo / "metrics" / "render" / f"{scene}.json").read_text())["images"] > 0
        for name in ("mosaic.gif", "masks.png"):
            assert (tiny_repo / "plots" / "render" / scene / name).stat().st_size > 0
        perc = json.loads((tiny_repo / "metrics" / "perception" / f"{scene}.json").read_text())
        assert perc["train"]["steps"] > 0 and all(perc[s]["mse"] >= 0 for s in ("ind", "ood"))
        assert (tiny_repo / "models" / "perception" / f"{scene}.pt").stat().st_size > 0
        assert (tiny_repo / "plots" / "perception" / scene / "reconstruction.png").stat().st_size > 0
        assert (tiny_repo / "dvclive" / "perception" / scene / "plots" / "metrics" / "train" / "loss.tsv").exists()
        check_points_contract(tiny_repo, scene)
        check_dynamics_outputs(tiny_repo, scene)
        check_baselines_outputs(tiny_repo, scene)
    check_evaluate_outputs(tiny_repo)
    lock = YAML(typ="safe").load((tiny_repo / "dvc.lock").read_text())
    assert {f"{stage}@{s}" for stage in STAGES for s in SCENES} | set(SINGLE) <= set(lock["stages"])


def check_baselines_outputs(repo: Path, scene: str) -> None:
    import math

    m = json.loads((repo / "metrics" / "baselines" / f"{scene}.json").read_text())
    for model in ("nerfdy", "ae"):
        assert m[model]["train"]["steps"] > 0
        assert (repo / "models" / "baselines" / scene / f"{model}.pt").stat().st_size > 0
        assert (repo / "dvclive" / "baselines" / scene / model / "plots" / "metrics" / "train" / "rgb.tsv").exists()
        for split in ("ind", "ood"):
            assert math.isfinite(m[model][split]["mse"]) and -1 <= m[model][split]["ssim"] <= 1
    for split in ("ind", "ood"):
        v = m["nerfdy"][split]["rollout"]["nerfdy"]["truth"]["chamfer_mean"]
        assert v is None or (math.isfinite(v) and v >= 0)
        rows = (repo / "plots" / "baselines" / scene / f"chamfer_{split}.csv").read_text().splitlines()
        assert rows[0] == "step,nerfdy_extracted,nerfdy_truth" and len(rows) > 1
    rollouts = open_store(repo / "data" / "baselines" / f"{scene}.zarr", scene)
    ours = open_store(repo / "data" / "rollouts" / f"{scene}.zarr", scene)
    assert sorted(rollouts["trajectories"].group_keys()) == sorted(ours["trajectories"].group_keys())
    for tid in rollouts["trajectories"].group_keys():  # the same start as ours
        assert rollouts[f"trajectories/{tid}"].attrs["start"] == ours[f"trajectories/{tid}"].attrs["start"]
    assert (repo / "plots" / "baselines" / scene / "reconstruction.png").stat().st_size > 0


def check_evaluate_outputs(repo: Path) -> None:
    """Every table and figure exists, the numbers are finite (or absent), and the report's
    Table 1 is the metrics files' values."""
    import math
    import re

    ev = json.loads((repo / "metrics" / "evaluate.json").read_text())
    report = (repo / "reports" / "results.md").read_text()
    assert "scale **tiny**" in report
    for scene in SCENES:
        perc = json.loads((repo / "metrics" / "perception" / f"{scene}.json").read_text())
        base = json.loads((repo / "metrics" / "baselines" / f"{scene}.json").read_text())
        for split in ("ind", "ood"):
            cell = ev["table1"][scene][split]
            assert cell["ours"]["mse"] == perc[split]["mse"] and cell["nerfdy"]["ssim"] == base["nerfdy"][split]["ssim"]
            assert cell["ae"]["mse"] == base["ae"][split]["mse"]
            for model in ("ours", "nerfdy", "ae"):
                assert math.isfinite(cell[model]["mse"]) and math.isfinite(cell[model]["ssim"])
    rows = {}
    for line in report.splitlines():
        m = re.match(r"\| (MSE|SSIM) \| (AE|NeRF-dy|Ours) \| (.*) \|$", line)
        if m:
            rows[(m[1], m[2])] = [float(v.strip("* ")) for v in m[3].split("|")]
    keys = {"AE": "ae", "NeRF-dy": "nerfdy", "Ours": "ours"}
    for (metric, model), values in rows.items():
        want = [ev["table1"][s][x][keys[model]][metric.lower()] for s in SCENES for x in ("ind", "ood")]
        np.testing.assert_allclose(values, want, rtol=0, atol=0.051 if metric == "MSE" else 5e-4)
    assert len(rows) == 6
    for v in ev["rollout"].values():
        for cell in v.values():
            for pred in cell.values():
                assert pred["truth"] is None or math.isfinite(pred["truth"])
    # the paired comparisons: on every cell, from the per-trajectory values the training stages wrote
    assert "## How sure the rollout comparisons are" in report
    for scene in SCENES:
        dyn = json.loads((repo / "metrics" / "dynamics" / f"{scene}.json").read_text())
        for split in ("ind", "ood"):
            ids = dyn[split]["trajectory_ids"]
            assert len(ids) == len(dyn[split]["model"]["truth"]["per_trajectory"]) > 0
            for other, c in ev["paired"]["rollout"][f"{scene}/{split}"].items():
                # the tiny NeRF-dy may decode no points of a trajectory: that one is not paired
                assert c["trajectories"] == len(ids) if other != "nerfdy" else c["trajectories"] <= len(ids)
                if c["ratio"] is None and other == "nerfdy":
                    continue
                assert 0 <= c["wins"] <= c["trajectories"] and c["low"] <= c["high"]
                assert all(math.isfinite(c[k]) and c[k] >= 0 for k in ("ratio", "low", "high"))
    assert set(ev["paired"]["ablation"]) == {"ind", "ood"} and set(ev["paired"]["wide_pusher"]) == {"w1", "w2", "w5"}
    figures = repo / "reports" / "figures"
    for name in [f"chamfer_{s}.png" for s in SCENES] + ["ablation_spacing_GranularPush.png", "wide_pusher.png"]:
        assert (figures / name).stat().st_size > 0
        assert f"figures/{name}" in report
    for s in SCENES:
        assert (figures / f"compare_{s}_ind.gif").stat().st_size > 0
    wide = json.loads((repo / "metrics" / "wide_pusher.json").read_text())
    assert set(wide) == {"w1", "w2", "w5"} and wide["w5"]["pusher_width"] == 5 * wide["w1"]["pusher_width"]
    abl = json.loads((repo / "metrics" / "ablation" / "GranularPush_no_spacing.json").read_text())
    assert abl["train"]["steps"] == json.loads((repo / "metrics" / "dynamics" / "GranularPush.json").read_text())[
        "train"]["steps"]


def check_points_contract(repo: Path, scene: str) -> None:
    from intphys.config import load_params
    from intphys.labels import CUBE0, FLUID, GRANULAR
    from intphys.points.run import extract_settings
    from intphys.points.store import read_points

    p = load_params(repo / "params.yaml")
    points = open_store(repo / "data" / "points" / f"{scene}.zarr", scene)
    render = open_store(repo / "data" / "render" / f"{scene}.zarr", scene)
    assert points.attrs["scale"] == "tiny"
    st = extract_settings(p, scene)  # the bars the points were kept at, for provenance
    assert points.attrs["occupancy_threshold"] == st.threshold
    assert points.attrs["cube_threshold"] == st.cube_threshold
    assert points.attrs["cube_labels"] == p.points.cube_labels
    assert sorted(points["trajectories"].group_keys()) == sorted(render["trajectories"].group_keys())
    region = np.asarray(p.points.regions[scene])
    allowed = {"FluidPour": {FLUID}, "FluidCubeShake": {FLUID} | {CUBE0 + k for k in range(3)},
               "GranularPush": {GRANULAR}}[scene]  # fmt: skip
    for tid in points["trajectories"].group_keys():
        g = points[f"trajectories/{tid}"]
        assert g["points"].dtype == np.float32 and g["labels"].dtype == np.uint8 and g["offsets"].dtype == np.int64
        offsets = g["offsets"][...]
        frames = render[f"trajectories/{tid}/rgb"].shape[0]
        assert offsets.shape == (frames + 1,) and offsets[0] == 0 and (np.diff(offsets) >= 0).all()
        assert offsets[-1] == g["points"].shape[0] == g["labels"].shape[0]
        assert g.attrs["split"] == render[f"trajectories/{tid}"].attrs["split"]
        for pts, labels in read_points(points, tid):
            assert set(np.unique(labels).tolist()) <= allowed
            assert ((pts >= region[0::2]) & (pts <= region[1::2])).all()
    m = json.loads((repo / "metrics" / "points" / f"{scene}.json").read_text())
    assert m["cells"]["queried_per_frame"] <= m["cells"]["grid"]
    assert (repo / "plots" / "points" / scene / "points.png").stat().st_size > 0
    header = (repo / "plots" / "points" / scene / "counts.csv").read_text().splitlines()[0]
    assert header == "frame,fluid,granular,cube0,cube1,cube2"


def check_dynamics_outputs(repo: Path, scene: str) -> None:
    import math

    from intphys.points.store import read_points

    m = json.loads((repo / "metrics" / "dynamics" / f"{scene}.json").read_text())
    # FluidCubeShake's tiny extraction always finds points; the others may find none to train on
    assert m["train"]["steps"] > 0 if scene == "FluidCubeShake" or m["train"]["windows"] else m["train"]["steps"] == 0
    for split in ("ind", "ood"):
        for pred in ("model", "static", "follow_shape"):
            v = m[split][pred]["truth"]["chamfer_mean"]
            assert v is None or (math.isfinite(v) and v >= 0)
        rows = (repo / "plots" / "dynamics" / scene / f"chamfer_{split}.csv").read_text().splitlines()
        assert rows[0].split(",")[0] == "step" and "model_truth" in rows[0] and len(rows) > 1
    rollouts = open_store(repo / "data" / "rollouts" / f"{scene}.zarr", scene)
    points = open_store(repo / "data" / "points" / f"{scene}.zarr", scene)
    for tid in rollouts["trajectories"].group_keys():
        pred, extracted = read_points(rollouts, tid), read_points(points, tid)
        assert len(pred) == len(extracted)
        start = rollouts[f"trajectories/{tid}"].attrs["start"]
        if start is None:
            assert all(len(p) == 0 for p, _ in pred)
            continue
        assert all(len(p) == 0 for p, _ in pred[:start])
        n = len(extracted[start][0])
        assert all(len(p) == n and np.isfinite(p).all() for p, _ in pred[start:])  # open loop: the same points
        np.testing.assert_array_equal(pred[start][0], extracted[start][0])
    assert (repo / "plots" / "dynamics" / scene / "rollout.gif").stat().st_size > 0
    assert (repo / "models" / "dynamics" / f"{scene}.pt").stat().st_size > 0


def test_second_repro_reruns_nothing(tiny_repo):
    res = dvc(tiny_repo, "repro")
    assert "Running stage" not in res.stdout
    status = dvc(tiny_repo, "status")
    assert "up to date" in status.stdout


def test_the_upper_bound_stages_exist_only_for_the_scenes_listed(tiny_repo):
    """With upper_bound.scenes empty (the default) the pipeline has no upper-bound stage;
    naming a scene adds its training on the tracked particles and its report, and
    nothing else reruns."""
    import math

    params = tiny_repo / "params.yaml"
    text = params.read_text()
    assert "\n  scenes: []" in text
    assert "upper_bound" not in dvc(tiny_repo, "stage", "list").stdout
    try:
        params.write_text(text.replace("\n  scenes: []", "\n  scenes: [FluidCubeShake]"))
        res = dvc(tiny_repo, "repro")
        ran = sorted(line.split("'")[1] for line in res.stdout.splitlines() if line.startswith("Running stage"))
        assert ran == ["train_upper_bound@FluidCubeShake", "upper_bound_report@FluidCubeShake"]
        m = json.loads((tiny_repo / "metrics" / "upper_bound" / "FluidCubeShake.json").read_text())
        assert m["train"]["supervision"] == "particles" and m["train"]["steps"] > 0
        for split in ("ind", "ood"):
            v = m[split]["model"]["truth"]["chamfer_mean"]
            assert math.isfinite(v) and v >= 0
        report = (tiny_repo / "reports" / "upper_bound" / "FluidCubeShake.md").read_text()
        assert "| InD | " in report and "| OoD | " in report and "nan" not in report
        assert (tiny_repo / "reports" / "upper_bound" / "FluidCubeShake.png").stat().st_size > 0
        assert "up to date" in dvc(tiny_repo, "status").stdout
    finally:
        params.write_text(text)

