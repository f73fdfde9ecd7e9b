"""The tiny pipeline through `dvc repro`, and dvc.yaml's view of the code."""

from __future__ import annotations

import ast
import json
from pathlib import Path

from ruamel.yaml import YAML

from intphys.config import SCENES
from intphys.io.stores import open_store

from .conftest import REPO, dvc

STAGES = ["simulate", "render", "train_perception"]  # the stages that exist so far, in pipeline order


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
    lock = YAML(typ="safe").load((tiny_repo / "dvc.lock").read_text())
    assert {f"{stage}@{s}" for stage in STAGES for s in SCENES} <= set(lock["stages"])


def test_second_repro_reruns_nothing(tiny_repo):
    res = dvc(tiny_repo, "repro")
    assert "Running stage" not in res.stdout
    status = dvc(tiny_repo, "status")
    assert "up to date" in status.stdout
