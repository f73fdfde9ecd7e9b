"""The sim store: contract, determinism, atomic writes and refusing incomplete stores."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr
from ruamel.yaml import YAML

from intphys.io.stores import StoreError, atomic_store, open_store, store_digest, write_array
from intphys.sim.store import open_sim, read_trajectory

from .conftest import NO_TORCH, REPO

SCENE = "FluidCubeShake"


def write_params(path: Path, frames: int | None = None, **simulate) -> Path:
    yaml = YAML()
    data = yaml.load((REPO / "params.yaml").read_text())
    data["scale"] = "tiny"
    if frames is not None:
        data["scales"]["tiny"]["frames_per_trajectory"] = frames
    for k, v in simulate.items():
        data["simulate"][k] = v
    with open(path, "w") as f:
        yaml.dump(data, f)
    return path


def run_stage(workdir: Path, params: Path, scene: str = SCENE, **kw) -> subprocess.CompletedProcess:
    cmd = [
        *NO_TORCH,
        str(REPO / "stages" / "simulate.py"),
        "--scene",
        scene,
        "--params",
        str(params),
        "--out",
        str(workdir / f"{scene}.zarr"),
        "--metrics",
        str(workdir / f"{scene}.json"),
    ]
    return subprocess.run(cmd, capture_output=True, text=True, **kw)


def store_bytes(path: Path) -> dict[str, bytes]:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    """The same tiny scene simulated twice: 1 worker x 1 thread, and 2 workers x 2 threads."""
    out = {}
    for name, kw in (
        ("serial", {"workers": 1, "threads_per_worker": 1}),
        ("parallel", {"workers": 2, "threads_per_worker": 2}),
    ):
        d = tmp_path_factory.mktemp(name)
        res = run_stage(d, write_params(d / "params.yaml", **kw))
        assert res.returncode == 0, res.stderr
        out[name] = d / f"{SCENE}.zarr"
    return out


def test_same_seed_same_bytes_for_any_worker_and_thread_count(stores):
    a, b = store_bytes(stores["serial"]), store_bytes(stores["parallel"])
    assert a.keys() == b.keys()
    assert all(a[k] == b[k] for k in a)


def test_contract(stores, params):
    root = open_sim(stores["serial"], SCENE)
    attrs = root.attrs.asdict()
    assert attrs["format_version"] == 1 and attrs["scene"] == SCENE and attrs["complete"] is True
    assert "units" in attrs and attrs["dt"] == pytest.approx(0.1)
    ids = sorted(root["trajectories"].group_keys())
    assert ids == ["000000", "000001", "000002", "000003"]
    splits = {}
    for tid in ids:
        g = root[f"trajectories/{tid}"]
        splits[tid] = (g.attrs["setting"], g.attrs["split"])
        pos, mat, inst = g["particles/position"], g["particles/material"], g["particles/instance"]
        f, n, three = pos.shape
        assert (f, three) == (params.scale_params.frames_per_trajectory, 3) and pos.dtype == np.float32
        assert mat.shape == (n,) and mat.dtype == np.int8 and inst.shape == (n,) and inst.dtype == np.int16
        m = mat[...]
        i = inst[...]
        assert set(np.unique(m)) <= {0, 1, 2}
        assert (i[m != 1] == -1).all() and (i[m == 1] >= 0).all()
        assert len(np.unique(i[m == 1])) == g.attrs["cubes"]
        sp = g["shapes/position"]
        assert sp.dtype == np.float32 and sp.shape[0] == f and sp.shape[2] == 3
        assert g["shapes/shape_index"].shape == (sp.shape[1],)
        assert g["shapes/pose"].shape == (f, len(g.attrs["shape_names"]), 4, 4)
        act = g["actions"]
        assert act.dtype == np.float32 and act.shape == (f, 2)
        # The action is the container's x-y: it matches the container's pose.
        pose = g["shapes/pose"][...]
        np.testing.assert_allclose(act[...], pose[:, 1, :2, 3], atol=1e-6)
    assert splits["000000"][0] == "Env1" and splits["000002"] == ("Extrapolate", "extrapolate")
    assert {splits["000000"][1], splits["000001"][1]} == {"train", "test"}


def test_reader_refuses_incomplete_store(stores, tmp_path):
    bad = tmp_path / "bad.zarr"
    shutil.copytree(stores["serial"], bad)
    root = zarr.open_group(str(bad), mode="r+")
    root.attrs["complete"] = False
    with pytest.raises(StoreError, match="incomplete store"):
        open_store(bad)
    with pytest.raises(StoreError, match="no such store"):
        open_store(tmp_path / "missing.zarr")
    with pytest.raises(StoreError, match="expected 'GranularPush'"):
        open_store(stores["serial"], "GranularPush")


def test_read_trajectory_round_trip(stores, params):
    root = open_sim(stores["serial"])
    t = read_trajectory(root, 0)
    frames = params.scale_params.frames_per_trajectory
    assert t["particles/position"].shape[0] == frames and t["attrs"]["setting"] == "Env1"


def test_bad_params_write_nothing(tmp_path):
    params = write_params(tmp_path / "params.yaml", workers=0)
    res = run_stage(tmp_path, params)
    assert res.returncode == 2
    assert "simulate.workers: expected a number > 0, got 0" in res.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["params.yaml"]


def test_exception_mid_stage_leaves_no_store(tmp_path):
    params = write_params(tmp_path / "params.yaml", workers=1)
    driver = (
        "import sys, runpy; sys.argv = sys.argv[1:]\n"
        "import intphys.sim.store as st\n"
        "calls = []\n"
        "orig = st.write_trajectory\n"
        "def boom(*a, **k):\n"
        "    calls.append(1)\n"
        "    if len(calls) == 2: raise RuntimeError('disk full')\n"
        "    return orig(*a, **k)\n"
        "st.write_trajectory = boom\n"
        "import importlib.util\n"
        f"spec = importlib.util.spec_from_file_location('sim_stage', {str(REPO / 'stages' / 'simulate.py')!r})\n"
        "mod = importlib.util.module_from_spec(spec); spec.loader.exec_module(mod)\n"
        "mod.write_trajectory = boom\n"
        "mod.main()\n"
    )
    cmd = [
        sys.executable,
        "-c",
        driver,
        "simulate",
        "--scene",
        SCENE,
        "--params",
        str(params),
        "--out",
        str(tmp_path / "x.zarr"),
        "--metrics",
        str(tmp_path / "x.json"),
    ]
    res = subprocess.run(cmd, capture_output=True, text=True)
    assert res.returncode != 0 and "disk full" in res.stderr
    assert not (tmp_path / "x.zarr").exists() and not (tmp_path / "x.json").exists()
    assert not list(tmp_path.glob(".x.zarr.tmp-*"))


def test_sigint_mid_stage_leaves_no_store_and_next_run_cleans_up(tmp_path):
    # long trajectories, so the stage is still running when the signal comes, however
    # slowly this test's polling is scheduled on a loaded machine
    params = write_params(tmp_path / "params.yaml", frames=400, workers=2)
    out = tmp_path / f"{SCENE}.zarr"

    def cmd(p: Path) -> list[str]:
        return [sys.executable, str(REPO / "stages" / "simulate.py"), "--scene", SCENE, "--params", str(p),
                "--out", str(out), "--metrics", str(tmp_path / "m.json")]  # fmt: skip

    proc = subprocess.Popen(cmd(params), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while time.time() < deadline and not list(tmp_path.glob(f".{out.name}.tmp-*/trajectories")):
        time.sleep(0.05)
    assert list(tmp_path.glob(f".{out.name}.tmp-*")), "the stage never started writing"
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=60)
    assert proc.returncode != 0
    assert not out.exists()
    assert not list(tmp_path.glob(f".{out.name}.tmp-*"))
    # A writer killed outright leaves its temp behind; the next run removes it.
    stale = tmp_path / f".{out.name}.tmp-99999999"
    (stale / "trajectories").mkdir(parents=True)
    res = subprocess.run(cmd(write_params(tmp_path / "short.yaml", workers=2)), capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert not stale.exists() and open_store(out).attrs["complete"] is True
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []


def test_metrics_written(stores):
    import json

    m = json.loads((stores["serial"].parent / f"{SCENE}.json").read_text())
    s = m["summary"]
    assert s["trajectories"] == 4 and s["non_finite"] == 0 and s["max_particles_in_walls"] == 0
    assert s["max_rigidity_error"] < 0.01
    assert os.path.getsize(stores["serial"].parent / f"{SCENE}.json") > 0


def test_store_digest_follows_the_values_not_the_chunks(tmp_path):
    data = np.arange(60, dtype=np.float32).reshape(20, 3)

    def store(name, values, chunks, attrs=None, split="train"):
        with atomic_store(tmp_path / name, "FluidPour", attrs) as root:
            g = root.create_group("000001")
            g.attrs["split"] = split
            write_array(g, "x", values, chunks=chunks)
        return store_digest(tmp_path / name)

    base = store("a.zarr", data, (20, 3))
    assert store("b.zarr", data, (7, 3)) == base  # chunking and compression are not content
    changed = data.copy()
    changed[13, 1] += 1
    assert store("c.zarr", changed, (20, 3)) != base
    assert store("d.zarr", data, (20, 3), {"occupancy_threshold": 0.3}) != base
    assert store("e.zarr", data, (20, 3), split="test") != base  # a trajectory's attributes count too
