"""The tiny pipeline through `dvc repro`, and dvc.yaml's view of the code."""

from __future__ import annotations

import ast
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from ruamel.yaml import YAML

from intphys.config import SCENES
from intphys.io.stores import open_store

from .conftest import REPO

STAGES = ["simulate"]  # the stages that exist so far, in pipeline order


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


def dvc_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env['PATH']}"
    env["DVC_NO_ANALYTICS"] = "1"
    return env


def dvc(cwd: Path, *args: str) -> subprocess.CompletedProcess:
    res = subprocess.run(
        [str(Path(sys.executable).parent / "dvc"), *args], cwd=cwd, env=dvc_env(), capture_output=True, text=True
    )
    assert res.returncode == 0, f"dvc {' '.join(args)} failed:\n{res.stdout}\n{res.stderr}"
    return res


@pytest.fixture(scope="module")
def tiny_repo(tmp_path_factory) -> Path:
    """A copy of the project with scale: tiny, reproduced once."""
    d = tmp_path_factory.mktemp("repo")
    for name in ("intphys", "stages"):
        shutil.copytree(REPO / name, d / name, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("dvc.yaml", ".dvcignore"):
        shutil.copy(REPO / name, d / name)
    (d / ".dvc").mkdir()
    shutil.copy(REPO / ".dvc" / "config", d / ".dvc" / "config")
    text = (REPO / "params.yaml").read_text()
    assert "\nscale: default\n" in text
    (d / "params.yaml").write_text(text.replace("\nscale: default\n", "\nscale: tiny\n"))
    subprocess.run(["git", "init", "-q"], cwd=d, check=True)
    dvc(d, "repro")
    return d


def test_tiny_pipeline_reproduces_every_stage(tiny_repo):
    for scene in SCENES:
        root = open_store(tiny_repo / "data" / "sim" / f"{scene}.zarr", scene)
        assert root.attrs["scale"] == "tiny"
        m = json.loads((tiny_repo / "metrics" / "simulate" / f"{scene}.json").read_text())
        assert m["summary"]["non_finite"] == 0 and m["summary"]["max_particles_in_walls"] == 0
    lock = YAML(typ="safe").load((tiny_repo / "dvc.lock").read_text())
    assert {f"simulate@{s}" for s in SCENES} <= set(lock["stages"])


def test_second_repro_reruns_nothing(tiny_repo):
    res = dvc(tiny_repo, "repro")
    assert "Running stage" not in res.stdout
    status = dvc(tiny_repo, "status")
    assert "up to date" in status.stdout
