"""Shared fixtures: Taichi is initialised once per test session, on the CPU; the tiny
pipeline is reproduced once per session, in a copy of the project."""

from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from intphys.config import Params, load_params

REPO = Path(__file__).resolve().parents[1]

NO_TORCH = [
    sys.executable, "-c",
    "import runpy, sys; sys.modules['torch'] = None; sys.argv = sys.argv[1:];"
    " runpy.run_path(sys.argv[0], run_name='__main__')",
]  # fmt: skip
"""Runs the script that follows as ``python`` would, with torch unimportable: simulate and
render need none, and importing it costs each of their processes about 3 s."""


@pytest.fixture(scope="session")
def taichi_cpu():
    from intphys.sim.run import init_taichi

    init_taichi("cpu", 1)


@pytest.fixture(autouse=True)
def _restore_torch_threads():
    """A test that sets torch's thread count does not leak it into the next (a leaked
    1-thread setting once flipped another test's overfit margin)."""
    torch = sys.modules.get("torch")
    before = torch.get_num_threads() if torch else None
    yield
    torch = sys.modules.get("torch")
    if torch is not None and before is not None:
        torch.set_num_threads(before)


@pytest.fixture(scope="session")
def params() -> Params:
    """The shipped params at the tiny scale."""
    return dataclasses.replace(load_params(REPO / "params.yaml"), scale="tiny")


def at_scale(p: Params, **scale_fields) -> Params:
    """params with fields of the active scale replaced (e.g. particle_count_scale)."""
    scales = dict(p.scales)
    scales[p.scale] = dataclasses.replace(scales[p.scale], **scale_fields)
    return dataclasses.replace(p, scales=scales)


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


@pytest.fixture(scope="session")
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
    # a clone has commits; dvclive reads the current revision
    subprocess.run(["git", "add", "-A"], cwd=d, check=True)
    git_user = ["-c", "user.name=intphys-tests", "-c", "user.email=tests@intphys.invalid"]
    subprocess.run(["git", *git_user, "commit", "-qm", "tiny pipeline"], cwd=d, check=True)
    dvc(d, "repro")
    return d
