"""Point extraction: grid, occupancy, visual hull, coarse pass, labels, farthest point sampling."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from intphys.config import load_params
from intphys.labels import BACKGROUND, CUBE0, FLUID, SHAPE, cube_label
from intphys.perception.model import N_LABELS, label_to_class, project_points
from intphys.perception.rays import pixel_rays
from intphys.points.extract import (
    ExtractSettings,
    Grid,
    candidate_cells,
    dilate_cube_masks,
    extract_frame,
    in_visual_hull,
    occupancy,
    vote_cube_labels,
)
from intphys.points.fps import farthest_points, farthest_points_naive, sample_count
from intphys.points.run import cube_stability, extract_settings
from intphys.render.cameras import camera_rig

from .conftest import REPO

CENTRE, RADIUS = np.array([0.1, -0.2, 0.6]), 0.45


class AnalyticField:
    """A field of known density and labels: ``regions`` is a list of (centre, radius,
    label); density ``sigma`` inside a ball, 0 outside."""

    def __init__(self, regions, sigma=1e3, sigmas=None):
        self.regions, self.sigma, self.calls = regions, sigma, 0
        self.sigmas = sigmas or {}  # label -> its own density

    def query(self, feats, w2c, K, image_size, x):
        self.calls += x.shape[1]
        sigma = torch.zeros(x.shape[:2])
        logits = torch.full((*x.shape[:2], N_LABELS), -10.0)
        logits[..., 0] = 0.0
        for centre, radius, label in self.regions:
            inside = (x - torch.tensor(centre, dtype=x.dtype)).norm(dim=-1) <= radius
            sigma[inside] = self.sigmas.get(label, self.sigma)
            cls = int(label_to_class(torch.tensor(label)))
            logits[inside] = -10.0
            logits[..., cls][inside] = 10.0
        return torch.zeros(*x.shape[:2], 3), sigma, logits


def cameras(size=48):
    p = load_params(REPO / "params.yaml")
    return camera_rig(p.render.cameras["FluidCubeShake"], 6, size)


def silhouettes(w2c, K, size, regions):
    """Masks (V, H, W) of the balls ``regions``: a pixel whose ray meets one takes its label."""
    rows, cols = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    pix = torch.from_numpy(np.stack([cols.ravel(), rows.ravel()], -1))
    masks = np.zeros((len(w2c), size, size), np.uint8)
    for v in range(len(w2c)):
        o, d = (a.numpy().astype(np.float64) for a in pixel_rays(pix, torch.from_numpy(w2c[v]), torch.from_numpy(K[v])))
        for centre, radius, label in regions:
            oc = o - np.asarray(centre)
            b = (oc * d).sum(1)
            hit = b**2 - ((oc**2).sum(1) - radius**2) >= 0
            masks[v].reshape(-1)[hit] = label
    return masks


def settings(n=24, coarse=1, ratio=1.0, minimum=1):
    return ExtractSettings(grid=Grid((-1.0, 1.0, -1.0, 1.0, 0.0, 1.4), (n, n, n)), threshold=0.99,
                           coarse_factor=coarse, coarse_occupancy=0.5, fps_ratio=ratio, min_points=minimum,
                           chunk=4096)  # fmt: skip


def test_grid_centres_and_occupancy():
    g = Grid((0.0, 2.0, 0.0, 1.0, -1.0, 1.0), (2, 1, 4))
    c = g.centres()
    assert c.shape == (8, 3)
    np.testing.assert_allclose(c[0], [0.5, 0.5, -0.75])
    np.testing.assert_allclose(c[-1], [1.5, 0.5, 0.75])
    np.testing.assert_allclose(g.delta, (1.0 * 1.0 * 0.5) ** (1 / 3))
    occ = occupancy(torch.tensor([0.0, -np.log(0.01) / 0.1]), 0.1)
    np.testing.assert_allclose(occ.numpy(), [0.0, 0.99], atol=1e-6)


@pytest.mark.parametrize("coarse", [1, 2, 3])
def test_a_ball_of_density_is_extracted_within_one_cell(coarse):
    w2c, K = cameras()
    regions = [(CENTRE, RADIUS, FLUID)]
    masks = silhouettes(w2c, K, 48, regions)
    st = settings(coarse=coarse)
    field = AnalyticField(regions)
    pts, labels, stats = extract_frame(field, torch.zeros(1), w2c, K, masks, (48, 48), st)
    cell = float(np.linalg.norm(st.grid.step))
    r = np.linalg.norm(pts - CENTRE, axis=1)
    assert (labels == FLUID).all() and (r <= RADIUS + cell / 2).all()
    # every cell centre well inside the ball is found
    centres = st.grid.centres()
    inner = np.linalg.norm(centres - CENTRE, axis=1) <= RADIUS - cell / 2
    found = {tuple(p) for p in np.round(pts, 5)}
    assert all(tuple(c) in found for c in np.round(centres[inner], 5))
    # the hull (and the coarse pass) spared most of the grid's queries
    assert stats["queried"] < 0.25 * np.prod(st.grid.shape)


def test_the_visual_hull_keeps_every_cell_of_the_objects_and_drops_background():
    w2c, K = cameras()
    regions = [(CENTRE, RADIUS, FLUID)]
    masks = silhouettes(w2c, K, 48, regions)
    st = settings()
    centres = st.grid.centres()
    hull = in_visual_hull(centres, w2c, K, masks)
    inside = np.linalg.norm(centres - CENTRE, axis=1) <= RADIUS
    assert hull[inside].all()
    assert not hull[np.linalg.norm(centres - CENTRE, axis=1) > 2 * RADIUS].any()
    # all background: nothing is kept; a point behind every camera is never seen
    assert not in_visual_hull(centres, w2c, K, np.zeros_like(masks)).any()
    assert not in_visual_hull(np.array([[0.0, 0.0, 100.0]], np.float32), w2c, K, masks + 1).any()


def test_the_coarse_pass_finds_what_the_dense_query_finds():
    w2c, K = cameras()
    regions = [(CENTRE, RADIUS, FLUID), ((-0.6, 0.6, 0.3), 0.12, cube_label(0))]
    masks = silhouettes(w2c, K, 48, regions)
    dense = extract_frame(AnalyticField(regions), torch.zeros(1), w2c, K, masks, (48, 48), settings())
    coarse_field = AnalyticField(regions)
    coarse = extract_frame(coarse_field, torch.zeros(1), w2c, K, masks, (48, 48), settings(coarse=2))
    np.testing.assert_array_equal(dense[0], coarse[0])
    np.testing.assert_array_equal(dense[1], coarse[1])
    assert coarse[2]["queried"] < dense[2]["queried"]


def test_labels_come_from_the_field_and_shapes_and_background_are_dropped():
    w2c, K = cameras()
    regions = [(CENTRE, RADIUS, FLUID), ((-0.6, 0.6, 0.3), 0.15, cube_label(1)), ((0.7, 0.7, 0.3), 0.15, SHAPE),
               ((-0.6, -0.6, 0.3), 0.15, BACKGROUND)]  # fmt: skip
    masks = silhouettes(w2c, K, 48, regions[:3])
    masks[masks == 0] = SHAPE  # no carving: the labels alone must drop the shape and the background
    pts, labels, _ = extract_frame(AnalyticField(regions), torch.zeros(1), w2c, K, masks, (48, 48), settings())
    assert set(np.unique(labels)) == {FLUID, cube_label(1)}
    cube = pts[labels == cube_label(1)]
    assert len(cube) and (np.linalg.norm(cube - (-0.6, 0.6, 0.3), axis=1) <= 0.15 + 0.1).all()
    fluid = pts[labels == FLUID]
    assert (np.linalg.norm(fluid - CENTRE, axis=1) <= RADIUS + 0.1).all()


def test_cube_cells_are_kept_above_their_own_bar_and_nothing_else_changes():
    w2c, K = cameras()
    regions = [(CENTRE, RADIUS, FLUID), ((-0.6, 0.6, 0.3), 0.2, cube_label(0))]
    masks = silhouettes(w2c, K, 48, regions)
    st = dataclasses.replace(settings(), threshold=0.5)
    faint = -np.log(1 - 0.45) / st.grid.delta  # the cube's occupancy: 0.45
    field = AnalyticField(regions, sigmas={cube_label(0): faint})
    pts, labels, _ = extract_frame(field, torch.zeros(1), w2c, K, masks, (48, 48), st)
    assert set(np.unique(labels)) == {FLUID}  # under the scene's bar the cube vanishes
    low = dataclasses.replace(st, cube_threshold=0.4)
    pts2, labels2, _ = extract_frame(field, torch.zeros(1), w2c, K, masks, (48, 48), low)
    cube = pts2[labels2 == cube_label(0)]
    assert len(cube) and (np.linalg.norm(cube - (-0.6, 0.6, 0.3), axis=1) <= 0.2 + 0.1).all()
    np.testing.assert_array_equal(pts2[labels2 == FLUID], pts[labels == FLUID])


def test_cube_stability_counts_the_frames_a_shown_cube_has_no_point():
    c = cube_label(0)
    frames = [(np.zeros((n, 3)), np.full(n, c, np.uint8)) for n in (8, 0, 0, 8)]
    masks = np.zeros((4, 2, 8, 8), np.uint8)
    masks[1, 1, :4, :3] = c  # frame 1: 12 pixels in one view, shown; frame 2: 9, hidden
    masks[2, 0, :3, :3] = c
    s = cube_stability(frames, [c], masks)[c]
    assert s["frames_without_points"] == 2 and s["frames_without_points_while_shown"] == 1
    assert "frames_without_points_while_shown" not in cube_stability(frames, [c])[c]


def test_the_cube_bar_applies_to_scenes_with_cubes_and_bounds_the_coarse_pass():
    p = load_params(REPO / "params.yaml")
    pt = p.points
    shake, push = extract_settings(p, "FluidCubeShake"), extract_settings(p, "GranularPush")
    assert shake.cube_threshold == pt.cube_threshold[p.scale]
    assert shake.coarse_occupancy == min(pt.coarse_occupancy, shake.threshold, shake.cube_threshold)
    assert push.cube_threshold == push.threshold == pt.occupancy_threshold["GranularPush"][p.scale]


def test_cube_cells_take_the_cube_the_masks_show_ties_and_unseen_keep_the_fields_label():
    w2c, K = cameras()
    ball = ((-0.3, 0.4, 0.4), 0.2)
    # the field calls the ball cube 1 (as a head that never saw a third cube would); the masks show cube 2
    regions = [(CENTRE, 0.2, FLUID), (*ball, cube_label(1))]
    masks = silhouettes(w2c, K, 48, [(CENTRE, 0.2, FLUID), (*ball, cube_label(2))])
    field = AnalyticField(regions)
    head = extract_frame(field, torch.zeros(1), w2c, K, masks, (48, 48), settings())
    voting = dataclasses.replace(settings(), cube_votes=True)
    voted = extract_frame(field, torch.zeros(1), w2c, K, masks, (48, 48), voting)
    assert set(np.unique(head[1])) == {FLUID, cube_label(1)}
    assert set(np.unique(voted[1])) == {FLUID, cube_label(2)}  # every cube cell re-labelled, the fluid untouched
    np.testing.assert_array_equal(np.sort(head[0], 0), np.sort(voted[0], 0))  # the same cells
    # by hand, one point seen by all 6 views, the others' pixels fluid
    pt = np.array([[-0.3, 0.4, 0.4]], np.float32)
    far = silhouettes(w2c, K, 48, [((-0.3, 0.4, 0.4), 0.05, 1)]) == 0  # pixels away from the point

    def shown(*cubes):
        return np.where(far, FLUID, np.asarray(cubes, np.uint8)[:, None, None]).astype(np.uint8)

    def vote(label, m):
        return int(vote_cube_labels(pt, np.array([label], np.uint8), w2c, K, m)[0])

    c0, c1, c2 = cube_label(0), cube_label(1), cube_label(2)
    assert vote(c2, shown(c0, c0, c0, c2, c2, c2)) == c2  # a tie keeps the field's label
    assert vote(c2, shown(c0, c0, c0, c0, c2, c2)) == c0  # the majority wins
    assert vote(c1, shown(c2, c2, FLUID, FLUID, BACKGROUND, c2)) == c2  # views without a cube do not vote
    assert vote(c1, shown(FLUID, FLUID, FLUID, BACKGROUND, BACKGROUND, SHAPE)) == c1  # no cube seen: kept
    assert vote(FLUID, shown(c2, c2, c2, c2, c2, c2)) == FLUID  # only cube cells are voted


def test_dilated_cube_masks_grow_into_free_pixels_only_and_let_an_edge_cell_vote():
    c0, c1, c2 = cube_label(0), cube_label(1), cube_label(2)
    m = np.full((1, 12, 12), FLUID, np.uint8)
    m[0, 0:2, :] = SHAPE
    m[0, 3, 2:5] = SHAPE  # a wall's edge just above cube 1
    m[0, 4:7, 2:5] = c1
    m[0, 4:7, 6:9] = c2  # one free column between the two cubes
    m[0, 10:12, 10:12] = c0  # in the image's corner
    d = dilate_cube_masks(m, 1)
    assert (d[0, 3:8, 1] == c1).all() and (d[0, 3:8, 9] == c2).all()  # each grew by a pixel
    assert (d[0, 4:7, 5] == FLUID).all()  # the column both reach stays as it was
    assert (d[0, 9, 9:12] == c0).all() and (d[0, 10:12, 9] == c0).all()
    assert (d[0, 3, 2:5] == c1).all() and (d[0, 0:2] == SHAPE).all()  # any pixel no cube holds, only within reach
    assert (d[m >= CUBE0] == m[m >= CUBE0]).all()  # no cube pixel changes hands
    assert dilate_cube_masks(m, 0) is m
    # a cell whose centre projects just beside the cube's silhouette in every view votes with the dilation
    w2c, K = cameras()
    pt = np.array([[0.0, 0.0, 0.5]], np.float32)
    uv = project_points(torch.from_numpy(pt)[None], torch.from_numpy(w2c), torch.from_numpy(K))[0][0].numpy()
    beside = np.full((len(w2c), 48, 48), FLUID, np.uint8)
    for i, (u, v) in enumerate(np.floor(uv[:, 0]).astype(int)):
        beside[i, v - 3:v + 4, u + 1:u + 6] = c2  # the cube begins one pixel right of the cell's pixel
    assert int(vote_cube_labels(pt, np.array([c1], np.uint8), w2c, K, beside)[0]) == c1  # no vote: the head's
    assert int(vote_cube_labels(pt, np.array([c1], np.uint8), w2c, K, beside, dilation=1)[0]) == c2


def test_each_object_is_subsampled_to_its_ratio():
    w2c, K = cameras()
    regions = [(CENTRE, RADIUS, FLUID), ((-0.6, 0.6, 0.3), 0.12, cube_label(0))]
    masks = silhouettes(w2c, K, 48, regions)
    full = extract_frame(AnalyticField(regions), torch.zeros(1), w2c, K, masks, (48, 48), settings())
    part = extract_frame(AnalyticField(regions), torch.zeros(1), w2c, K, masks, (48, 48),
                         settings(ratio=0.1, minimum=20))  # fmt: skip
    for lab in (FLUID, cube_label(0)):
        n = int((full[1] == lab).sum())
        assert int((part[1] == lab).sum()) == sample_count(n, 0.1, 20)
    # the kept points are a subset of the occupied cells
    found = {tuple(p) for p in np.round(full[0], 5)}
    assert all(tuple(p) in found for p in np.round(part[0], 5))


def test_farthest_point_sampling_agrees_with_the_naive_reference():
    rng = np.random.default_rng(4)
    for n, m in ((500, 50), (2000, 300), (10, 10), (10, 30)):
        x = rng.normal(size=(n, 3)).astype(np.float32)
        np.testing.assert_array_equal(farthest_points(x, m), farthest_points_naive(x, m))
    # the samples spread: the minimum pairwise distance beats that of a random subset
    x = rng.random((3000, 3)).astype(np.float32)
    pick = x[farthest_points(x, 100)]
    rand = x[rng.choice(3000, 100, replace=False)]

    def min_dist(p):
        d = np.linalg.norm(p[:, None] - p[None], axis=-1)
        return d[np.triu_indices(len(p), 1)].min()

    assert min_dist(pick) > 2 * min_dist(rand)
    # the result does not depend on the input order (up to the permutation)
    perm = rng.permutation(3000)
    np.testing.assert_array_equal(np.sort(perm[farthest_points(x[perm], 100)]), np.sort(farthest_points(x, 100)))
    assert sample_count(1000, 0.05, 8) == 50 and sample_count(100, 0.05, 8) == 8 and sample_count(5, 0.05, 8) == 5


def test_candidate_cells_without_a_coarse_pass_are_the_hull():
    w2c, K = cameras()
    regions = [(CENTRE, RADIUS, FLUID)]
    masks = silhouettes(w2c, K, 48, regions)
    st = settings()
    idx = candidate_cells(AnalyticField(regions), torch.zeros(1), None, None, (48, 48), w2c, K, masks, st)
    hull = in_visual_hull(st.grid.centres(), w2c, K, masks)
    assert len(idx) == hull.sum()


# --- the stage's refusals -------------------------------------------------------------
def run_extract(repo, scene, out, params=None, checkpoint=None):
    import subprocess
    import sys

    cmd = [
        sys.executable, str(repo / "stages" / "extract_points.py"), "--scene", scene,
        "--params", str(params or repo / "params.yaml"), "--render", str(repo / "data" / "render" / f"{scene}.zarr"),
        "--sim", str(repo / "data" / "sim" / f"{scene}.zarr"),
        "--checkpoint", str(checkpoint or repo / "models" / "perception" / f"{scene}.pt"),
        "--out", str(out), "--metrics", str(out.with_suffix(".json")), "--plots", str(out.with_suffix(".plots")),
    ]  # fmt: skip
    return subprocess.run(cmd, capture_output=True, text=True)


def test_extract_points_refuses_a_missing_or_mismatched_checkpoint_before_any_work(tiny_repo, tmp_path):
    scene = "FluidCubeShake"
    out = tmp_path / "points.zarr"
    res = run_extract(tiny_repo, scene, out, checkpoint=tmp_path / "none.pt")
    assert res.returncode == 2 and "no such checkpoint" in res.stderr
    # a field trained under other perception params is refused, naming the key
    text = (tiny_repo / "params.yaml").read_text()
    assert "  label_loss_weight: 0.05" in text
    other = tmp_path / "params.yaml"
    other.write_text(text.replace("  label_loss_weight: 0.05", "  label_loss_weight: 0.07"))
    res = run_extract(tiny_repo, scene, out, params=other)
    assert res.returncode == 2 and "perception.label_loss_weight" in res.stderr
    # bad params name their key
    other.write_text(text.replace("coarse_factor: 2", "coarse_factor: 0"))
    res = run_extract(tiny_repo, scene, out, params=other)
    assert res.returncode == 2 and "points.coarse_factor" in res.stderr
    assert not out.exists() and not list(tmp_path.glob(".points.zarr.tmp-*"))
    assert not out.with_suffix(".json").exists()


def test_pack_and_unpack_frames_round_trip():
    from intphys.points.store import pack_frames, unpack_frames

    rng = np.random.default_rng(0)
    frames = [(rng.random((n, 3)).astype(np.float32), rng.integers(0, 12, n).astype(np.uint8)) for n in (3, 0, 5)]
    points, labels, offsets = pack_frames(frames)
    assert points.shape == (8, 3) and labels.shape == (8,) and offsets.tolist() == [0, 3, 3, 8]
    back = unpack_frames(points, labels, offsets)
    assert len(back) == 3
    for (p0, l0), (p1, l1) in zip(frames, back, strict=True):
        np.testing.assert_array_equal(p0, p1)
        np.testing.assert_array_equal(l0, l1)
    empty = pack_frames([])
    assert empty[0].shape == (0, 3) and empty[2].tolist() == [0]


def test_the_keep_bar_compares_the_float32_occupancy_with_the_exact_threshold():
    # An occupancy that rounds to float32(0.3) (0.30000001) is above 0.3 and kept. The
    # comparison's dtype decides it: float32 against a Python float compares at float32
    # (NumPy 2: not above), against a float64 array at float64 (above). 60f5839 moved from
    # the first to the second (the per-label bar); this pins it, as the two keep different cells.
    w2c, K = cameras()
    regions = [(CENTRE, RADIUS, FLUID)]
    masks = silhouettes(w2c, K, 48, regions)
    st = dataclasses.replace(settings(), threshold=0.3)
    target = np.float32(0.3)
    sigma = np.float32(-np.log(1 - 0.3) / st.grid.delta)
    for _ in range(64):  # walk sigma by float32 steps until the occupancy is float32(0.3) exactly
        occ = np.float32(1.0) - np.exp(-np.array([sigma], np.float32) * st.grid.delta)[0]
        if occ == target:
            break
        sigma = np.nextafter(sigma, np.float32(np.inf if occ < target else -np.inf), dtype=np.float32)
    assert occ == target and float(occ) > 0.3 and not occ > 0.3  # the second at float64, the third at float32
    pts, labels, _ = extract_frame(AnalyticField(regions, sigma=float(sigma)), torch.zeros(1), w2c, K, masks,
                                   (48, 48), st)  # fmt: skip
    assert len(pts) and set(np.unique(labels)) == {FLUID}
