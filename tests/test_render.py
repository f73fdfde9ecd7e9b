"""The render stage: its store's contract, masks against the truth, cameras against the
simulator, repeatability, and refusals. Stage outputs come from the session's tiny
pipeline (``tiny_repo``); the geometry and colour prior are also tested on their own."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from intphys import labels as L
from intphys.config import SCENES, ConfigError, HsvRange, load_params
from intphys.io.sim import open_sim, read_trajectory, trajectory_ids
from intphys.io.stores import StoreError
from intphys.render.cameras import project
from intphys.render.colour_prior import colour_mask, colour_mask_naive, prior_ranges, rgb_to_hsv_naive
from intphys.render.geometry import cube_template, fluid_surface, rigid_fit
from intphys.render.store import IMAGE_KEYS, open_render, read_cameras

from .conftest import NO_TORCH, REPO


def run_stage(repo: Path, scene: str, out: Path, params: Path | None = None, **kw) -> subprocess.CompletedProcess:
    cmd = [
        *NO_TORCH, str(repo / "stages" / "render.py"), "--scene", scene,
        "--params", str(params or repo / "params.yaml"), "--sim", str(repo / "data" / "sim" / f"{scene}.zarr"),
        "--out", str(out), "--metrics", str(out.with_suffix(".json")), "--plots", str(out.with_suffix(".plots")),
    ]  # fmt: skip
    return subprocess.run(cmd, capture_output=True, text=True, **kw)


@pytest.fixture(scope="module")
def renders(tiny_repo) -> dict[str, Path]:
    return {s: tiny_repo / "data" / "render" / f"{s}.zarr" for s in SCENES}


# --- the contract -------------------------------------------------------------------
@pytest.mark.parametrize("scene", SCENES)
def test_render_store_contract(tiny_repo, renders, scene):
    root = open_render(renders[scene], scene)
    sim = open_sim(tiny_repo / "data" / "sim" / f"{scene}.zarr", scene)
    a = root.attrs.asdict()
    assert a["format_version"] == 1 and a["scene"] == scene and a["complete"] is True and "units" in a
    h, w, v = a["height"], a["width"], a["views"]
    assert (h, w, v) == (48, 48, 6)
    w2c, K = read_cameras(root)
    assert w2c.shape == (v, 4, 4) and K.shape == (v, 3, 3) and w2c.dtype == K.dtype == np.float32
    np.testing.assert_allclose(w2c[:, 3], np.tile([0, 0, 0, 1], (v, 1)))
    rot = w2c[:, :3, :3]
    np.testing.assert_allclose(rot @ rot.transpose(0, 2, 1), np.tile(np.eye(3), (v, 1, 1)), atol=1e-5)
    ids = trajectory_ids(sim)
    assert sorted(root["trajectories"].group_keys()) == ids
    for tid in ids:
        g, s = root[f"trajectories/{tid}"], sim[f"trajectories/{tid}"]
        assert g.attrs["setting"] == s.attrs["setting"] and g.attrs["split"] == s.attrs["split"]
        frames = s["particles/position"].shape[0]
        assert g["rgb"].shape == (frames, v, h, w, 3)
        for key in IMAGE_KEYS:
            arr = g[key]
            assert arr.dtype == np.uint8
            assert arr.chunks == (1, 1, h, w, *arr.shape[4:])  # one frame of one view
            assert arr.shards == (frames, 1, h, w, *arr.shape[4:])  # one file per video
        assert set(np.unique(g["segmentation"][...])) <= {0, L.FLUID, L.GRANULAR, L.SHAPE, 10, 11, 12}


def test_mask_is_the_colour_prior_of_rgb_alone(tiny_repo, renders):
    p = load_params(tiny_repo / "params.yaml")
    for scene in SCENES:
        g = open_render(renders[scene], scene)["trajectories/000000"]
        rgb = g["rgb"][...]
        np.testing.assert_array_equal(g["mask"][...], colour_mask(rgb, prior_ranges(p.render.colour_prior, scene)))


# --- masks against the renderer's truth ----------------------------------------------
@pytest.mark.parametrize("scene", SCENES)
def test_colour_prior_masks_match_the_true_segmentation(tiny_repo, renders, scene):
    from scipy.ndimage import maximum_filter, minimum_filter

    supersampled = load_params(tiny_repo / "params.yaml").render.appearance.supersampling[scene] > 1
    root = open_render(renders[scene], scene)
    inter: dict[int, int] = {}
    union: dict[int, int] = {}
    wrong = at_edges = 0
    for tid in root["trajectories"].group_keys():
        g = root[f"trajectories/{tid}"]
        mask, seg = g["mask"][...], g["segmentation"][...]
        for lab in np.unique(np.concatenate([np.unique(mask), np.unique(seg)])):
            if lab == 0:
                continue
            inter[lab] = inter.get(lab, 0) + int(((mask == lab) & (seg == lab)).sum())
            union[lab] = union.get(lab, 0) + int(((mask == lab) | (seg == lab)).sum())
        # the truth's label edges: pixels whose 3 x 3 neighbourhood holds two labels
        edge = maximum_filter(seg, size=(1, 1, 3, 3)) != minimum_filter(seg, size=(1, 1, 3, 3))
        miss = mask != seg
        wrong += int(miss.sum())
        at_edges += int((miss & edge).sum())
    iou = {lab: inter[lab] / union[lab] for lab in union}
    assert iou, "no labelled pixels"
    if supersampled:
        # an anti-aliased edge pixel blends two labels' colours while the truth keeps the
        # centre sample's label, so the masks may differ there (96.7% of the mismatches at 48 px)
        assert wrong > 0 and at_edges / wrong >= 0.95, (wrong, at_edges)
        need = dict.fromkeys(iou, 0.75)
    else:
        assert wrong == 0 or at_edges / wrong >= 0.95, (wrong, at_edges)
        need = {L.FLUID: 0.9, L.GRANULAR: 0.85, L.SHAPE: 0.9}
    for lab, value in iou.items():
        assert value >= need.get(lab, 0.9), (L.label_name(lab), value)
    metrics = json.loads((tiny_repo / "metrics" / "render" / f"{scene}.json").read_text())
    for lab, value in iou.items():
        assert metrics["iou"]["all"][L.label_name(lab)] == pytest.approx(value)
    if scene == "FluidCubeShake":  # Extrapolate's third cube, in a colour unseen in training
        assert L.cube_label(2) in iou


# --- cameras, images and the simulator agree ----------------------------------------
@pytest.mark.parametrize("scene", SCENES)
def test_projected_particles_land_on_their_own_label(tiny_repo, renders, scene):
    from intphys.render.run import make_renderer, set_rasteriser_threads

    p = load_params(tiny_repo / "params.yaml")
    set_rasteriser_threads(1)
    root = open_render(renders[scene], scene)
    sim = open_sim(tiny_repo / "data" / "sim" / f"{scene}.zarr", scene)
    w2c, K = read_cameras(root)
    renderer = make_renderer(p, scene)
    hits: dict[int, list[int]] = {}
    try:
        for tid in trajectory_ids(sim)[-2:]:  # the last two: Extrapolate, the most particles and cubes
            traj = read_trajectory(sim, tid)
            seg_store = root[f"trajectories/{tid}/segmentation"]
            renderer.begin(traj)
            mat, inst = traj["particles/material"], traj["particles/instance"]
            label = np.where(mat == 0, L.FLUID, np.where(mat == 2, L.GRANULAR, L.CUBE0 + inst)).astype(int)
            frames, spacing = len(traj["particles/position"]), traj["attrs"]["particle_spacing"]
            for f in (0, frames // 2, frames - 1):
                seg = renderer.render(f)[1]
                np.testing.assert_array_equal(seg, seg_store[f])  # the store holds what the renderer draws
                x = traj["particles/position"][f]
                # A drop of one or two particles is about a pixel across at this scale, so a
                # pixel-centre ray may miss it: only particles with company are tested.
                company = cKDTree(x).query_ball_point(x, 2.0 * spacing, return_length=True) >= 4
                for lb in np.unique(label):
                    # unoccluded: no other object lies in front of the particle
                    others = renderer.depth_of_others(int(lb))
                    for v in range(len(w2c)):
                        sel_p = (label == lb) & company
                        uv, z = project(x[sel_p], w2c[v].astype(np.float64), K[v].astype(np.float64))
                        col, row = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
                        ok = (col >= 0) & (col < seg.shape[2]) & (row >= 0) & (row < seg.shape[1]) & (z > 0)
                        col, row, z = col[ok], row[ok], z[ok]
                        d = others[v, row, col]
                        seen = (d == 0) | (d > z)
                        h = hits.setdefault(int(lb), [0, 0])
                        h[0] += int((seg[v, row[seen], col[seen]] == lb).sum())
                        h[1] += int(seen.sum())
    finally:
        renderer.close()
    assert hits
    for lb, (good, total) in hits.items():
        assert total >= 20, (L.label_name(lb), total)
        assert good / total >= 0.95, (L.label_name(lb), good, total)


# --- glass shapes ------------------------------------------------------------------------
def _fluid_pixels_at_start(p, traj) -> tuple[int, int]:
    """Fluid pixels in the colour prior's mask and in the true segmentation, first frame."""
    from intphys.render.run import make_renderer, set_rasteriser_threads

    set_rasteriser_threads(1)
    renderer = make_renderer(p, "FluidPour")
    try:
        renderer.begin(traj)
        rgb, seg = renderer.render(0)
    finally:
        renderer.close()
    mask = colour_mask(rgb, prior_ranges(p.render.colour_prior, "FluidPour"))
    return int((mask == L.FLUID).sum()), int((seg == L.FLUID).sum())


def test_water_in_a_glass_cup_is_seen_and_hidden_by_an_opaque_one(tiny_repo):
    """FluidPour's first frame holds all the water in the cup: through glass both the mask
    and the truth show it; with the cup opaque (opacity 1) neither does."""
    p = load_params(tiny_repo / "params.yaml")
    assert p.render.appearance.shape_opacity["FluidPour"] < 1.0
    sim = open_sim(tiny_repo / "data" / "sim" / "FluidPour.zarr", "FluidPour")
    traj = read_trajectory(sim, trajectory_ids(sim)[0])
    glass_mask, glass_seg = _fluid_pixels_at_start(p, traj)
    assert glass_seg >= 20 and glass_mask >= 0.9 * glass_seg, (glass_mask, glass_seg)
    opacity = {**p.render.appearance.shape_opacity, "FluidPour": 1.0}
    look = dataclasses.replace(p.render.appearance, shape_opacity=opacity)
    opaque = dataclasses.replace(p, render=dataclasses.replace(p.render, appearance=look))
    assert _fluid_pixels_at_start(opaque, traj) == (0, 0)


# --- anti-aliasing -------------------------------------------------------------------------
def test_supersampled_colour_is_the_block_mean_and_labels_the_centre_sample(tiny_repo):
    """s = 3: each colour pixel is the mean of its 3 x 3 block of a one-sample render at 3x
    the resolution (the reference: the same cameras, intrinsics scaled by 3); the labels
    and the depth are the one-sample render's at the same size, up to rare ties on an edge."""
    from intphys.render.renderer import FrameRenderer
    from intphys.render.run import scene_cameras, set_rasteriser_threads

    p = load_params(tiny_repo / "params.yaml")
    set_rasteriser_threads(1)
    sim = open_sim(tiny_repo / "data" / "sim" / "FluidPour.zarr", "FluidPour")
    traj = read_trajectory(sim, trajectory_ids(sim)[0])
    w2c, K, size = scene_cameras(p, "FluidPour")
    look, table = p.render.appearance, p.scenes.get("FluidPour").table_size_xy
    K3 = K.copy()
    K3[:, :2] *= 3
    out = {}
    for name, (side, k, s) in {"ss": (size, K, 3), "one": (size, K, 1), "big": (3 * size, K3, 1)}.items():
        r = FrameRenderer(side, side, w2c, k, look, table, look.shape_opacity["FluidPour"], s)
        try:
            r.begin(traj)
            out[name] = r.render(len(traj["particles/position"]) // 2, depth=True)
        finally:
            r.close()
    (rgb, seg, dep), (_, seg1, dep1), (big, _, _) = out["ss"], out["one"], out["big"]
    block = big.reshape(len(big), size, 3, size, 3, 3).astype(np.float64).mean((2, 4))
    np.testing.assert_array_equal(rgb, np.round(block).astype(np.uint8))
    assert np.abs(rgb.astype(int) - out["one"][0]).max() > 0  # it does anti-alias
    assert (seg == seg1).mean() >= 0.999 and (L.FLUID == seg).any()
    assert (np.isclose(dep, dep1, rtol=1e-4) | (seg != seg1)).mean() >= 0.999
    with pytest.raises(ValueError, match="supersampling: expected an odd integer"):
        FrameRenderer(size, size, w2c, K, look, table, 1.0, 2)


# --- repeatability and interruption ----------------------------------------------------
def test_same_inputs_same_bytes_for_any_worker_count(tiny_repo, renders, tmp_path):
    text = (tiny_repo / "params.yaml").read_text()
    two = "  workers: 2                        # processes, one trajectory each at a time (one GL"
    assert two in text
    params = tmp_path / "params.yaml"
    params.write_text(text.replace(two, two.replace("workers: 2", "workers: 1")))
    out = tmp_path / "FluidCubeShake.zarr"
    res = run_stage(tiny_repo, "FluidCubeShake", out, params)
    assert res.returncode == 0, res.stderr
    a, b = renders["FluidCubeShake"], out
    files = sorted(q.relative_to(a) for q in a.rglob("*") if q.is_file())
    assert files == sorted(q.relative_to(b) for q in b.rglob("*") if q.is_file())
    for rel in files:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    plots = tiny_repo / "plots" / "render" / "FluidCubeShake"
    for name in ("mosaic.gif", "masks.png"):
        assert (plots / name).read_bytes() == (out.with_suffix(".plots") / name).read_bytes()


def test_interrupted_render_leaves_no_store(tiny_repo, tmp_path):
    out = tmp_path / "GranularPush.zarr"
    # large images, so the stage is still running when the signal comes on a loaded machine
    params = tmp_path / "params.yaml"
    text = (tiny_repo / "params.yaml").read_text()
    assert "image_size: {tiny: 48," in text
    params.write_text(text.replace("image_size: {tiny: 48,", "image_size: {tiny: 320,"))
    cmd = [
        sys.executable, str(tiny_repo / "stages" / "render.py"), "--scene", "GranularPush",
        "--params", str(params), "--sim", str(tiny_repo / "data" / "sim" / "GranularPush.zarr"),
        "--out", str(out), "--metrics", str(tmp_path / "m.json"), "--plots", str(tmp_path / "plots"),
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.time() + 60
    while time.time() < deadline and not list(tmp_path.glob(".GranularPush.zarr.tmp-*/trajectories")):
        time.sleep(0.05)
    assert list(tmp_path.glob(".GranularPush.zarr.tmp-*")), "the stage never started writing"
    os.killpg(proc.pid, signal.SIGTERM)
    proc.wait(timeout=60)
    assert proc.returncode != 0
    assert not out.exists() and not (tmp_path / "m.json").exists()
    assert not list(tmp_path.glob(".GranularPush.zarr.tmp-*"))


# --- refusals ---------------------------------------------------------------------------
def test_missing_or_incomplete_sim_store_is_refused_before_work(tiny_repo, tmp_path):
    bad = tmp_path / "repo"
    (bad / "data" / "sim").mkdir(parents=True)
    (bad / "stages").symlink_to(tiny_repo / "stages")
    out = tmp_path / "out.zarr"
    res = run_stage(bad, "FluidPour", out, tiny_repo / "params.yaml")
    assert res.returncode == 2 and "no such store" in res.stderr
    assert not out.exists() and not out.with_suffix(".json").exists()
    with pytest.raises(StoreError, match="incomplete"):
        import zarr

        zarr.open_group(str(tmp_path / "x.zarr"), mode="w", zarr_format=3).attrs.update(
            {"format_version": 1, "scene": "FluidPour", "complete": False}
        )
        open_render(tmp_path / "x.zarr")


def test_sim_store_of_another_scale_is_refused(tiny_repo, tmp_path):
    params = tmp_path / "params.yaml"
    params.write_text((tiny_repo / "params.yaml").read_text().replace("\nscale: tiny\n", "\nscale: default\n"))
    out = tmp_path / "out.zarr"
    res = run_stage(tiny_repo, "FluidPour", out, params)
    assert res.returncode == 2 and "scale 'tiny'" in res.stderr and "rerun simulate" in res.stderr
    assert not out.exists()


@pytest.mark.parametrize(
    "old, new, key",
    [
        ("  views: 6\n", "  veiws: 6\n", "render.veiws: unknown key (did you mean 'views'?)"),
        ("image_size: {tiny: 48,", "image_size: {tiny: 4,", "render.image_size.tiny: expected an integer >= 8"),
        ("fluid: {hue: [95, 125]", "fluid: {hue: [95, 190]", "render.colour_prior.fluid.hue"),
        ("fov_y_deg: 45.0}\n    FluidCubeShake", "fov_y_deg: 180.0}\n    FluidCubeShake", "FluidPour.fov_y_deg"),
        ("      - {hue: [24, 38], saturation: [80, 255], value: [40, 255]}\n", "", "render.appearance.cube_rgb"),
    ],
)
def test_bad_render_params_name_the_key(tmp_path, old, new, key):
    text = (REPO / "params.yaml").read_text()
    assert old in text
    bad = tmp_path / "params.yaml"
    bad.write_text(text.replace(old, new, 1))
    with pytest.raises(ConfigError) as e:
        load_params(bad)
    assert key in str(e.value)


# --- the pieces on their own ---------------------------------------------------------
def test_colour_prior_matches_its_naive_reference():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (4, 64, 64, 3), dtype=np.uint8)
    import cv2

    hsv = np.stack([cv2.cvtColor(im, cv2.COLOR_RGB2HSV) for im in rgb])
    ref = rgb_to_hsv_naive(rgb)
    assert (np.abs(hsv.astype(int) - ref.astype(int)) <= [1, 1, 0]).all()  # rounding of H and S
    ranges = prior_ranges(load_params(REPO / "params.yaml").render.colour_prior, "FluidCubeShake")
    agree = (colour_mask(rgb, ranges) == colour_mask_naive(rgb, ranges)).mean()
    assert agree > 0.995


def test_every_colour_is_its_own_label_under_any_shading():
    p = load_params(REPO / "params.yaml")
    ap, cp = p.render.appearance, p.render.colour_prior
    expect = {"FluidPour": [(ap.fluid_rgb, L.FLUID), (ap.shape_rgb, L.SHAPE), (ap.table_rgb, 0)]}
    expect["FluidPour"].append((ap.background_rgb, 0))
    expect["GranularPush"] = [(ap.granular_rgb, L.GRANULAR), (ap.shape_rgb, L.SHAPE), (ap.table_rgb, 0)]
    expect["FluidCubeShake"] = [(c, L.cube_label(k)) for k, c in enumerate(ap.cube_rgb)] + [(ap.fluid_rgb, L.FLUID)]
    for scene, pairs in expect.items():
        ranges = prior_ranges(cp, scene)
        for rgb, lab in pairs:
            for shade in (0.4, 0.7, 1.0, 1.3):  # darker in shadow, brighter under the key light
                c = np.clip(np.array(rgb) * shade, 0, 255).astype(np.uint8)
                assert colour_mask(c[None, None], ranges)[0, 0] == lab, (scene, rgb, shade)


def test_wrapping_hue_range_holds_both_ends():
    red = HsvRange(hue=(170, 6), saturation=(50, 255), value=(40, 255))
    rgb = np.array([[[230, 30, 60], [230, 60, 30], [30, 230, 30]]], np.uint8)  # H ~ 175, ~ 4, 60
    np.testing.assert_array_equal(colour_mask(rgb, [(10, red)]), [[10, 10, 0]])


def test_rigid_fit_recovers_a_rotation_and_translation():
    rng = np.random.default_rng(3)
    tpl, half = cube_template(27, 0.1)
    assert half == pytest.approx(0.15) and tpl.shape == (27, 3)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    pts = tpl @ q.T + [0.3, -0.2, 0.5]
    pose = rigid_fit(tpl, pts)
    np.testing.assert_allclose(pose[:3, :3], q, atol=1e-9)
    np.testing.assert_allclose(pose[:3, 3], [0.3, -0.2, 0.5], atol=1e-9)
    with pytest.raises(ValueError, match="cube number"):
        cube_template(26, 0.1)


def test_fluid_surface_wraps_a_ball_of_particles():
    s = 0.05
    g = np.arange(-0.3, 0.3 + 1e-9, s)
    pts = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    ball = pts[np.linalg.norm(pts, axis=1) <= 0.25]
    v, faces, normals = fluid_surface(ball, s, 0.5, 0.4, 0.3)
    r = np.linalg.norm(v, axis=1)
    # the surface sits outside the outermost centres by about the particle radius
    assert 0.25 - 0.5 * s < r.min() and r.max() < 0.25 + 1.5 * s
    outward = (normals * v).sum(1) / r
    assert (outward > 0.5).mean() > 0.95
    assert faces.max() < len(v)
    # counter-clockwise seen from outside, so back-face culling keeps the near side
    face_normals = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    assert ((face_normals * v[faces].mean(1)).sum(1) > 0).all()
    np.testing.assert_allclose(v.mean(0), 0.0, atol=0.1 * s)  # no half-cell shift
    lone = fluid_surface(np.zeros((1, 3)), s, 0.5, 0.4, 0.3)[0]  # a lone drop: one particle's volume
    assert np.linalg.norm(lone, axis=1).mean() == pytest.approx(0.62 * s, rel=0.15)


def test_render_params_at_every_scale_load():
    p = load_params(REPO / "params.yaml")
    for scale in p.scales:
        q = dataclasses.replace(p, scale=scale)
        assert q.render.image_size[q.scale] >= 8
    assert p.render.image_size["paper"] >= 128 and 64 <= p.render.image_size["default"] <= 128
