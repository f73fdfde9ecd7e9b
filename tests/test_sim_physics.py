"""Physical validity of the solver, measured on simulated output."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from intphys.sim.checks import in_boxes, in_open_box_interior
from intphys.sim.metrics import rigidity_error
from intphys.sim.run import make_solver, simulate, simulate_trajectory, solver_settings
from intphys.sim.scenes import Scene, StaticController, cube_lattice, fill_box, open_box
from intphys.sim.solver import FLUID, GRANULAR, RIGID, ParticleSolver

from .conftest import at_scale

WALL = 0.03


def tank(p, spacing, size, fill_height, cubes=0, cube_size=0.3, density_ratio=0.5, seed=0) -> Scene:
    """Water (and floating cubes) at rest in a static open box centred on the table."""
    rng = np.random.default_rng(seed)
    boxes = open_box(1, size, WALL)
    lo = np.array([-size[0] / 2 + WALL, -size[1] / 2 + WALL, WALL])
    hi = np.array([size[0] / 2 - WALL, size[1] / 2 - WALL, size[2]])
    n = int(round((hi[0] - lo[0]) * (hi[1] - lo[1]) * fill_height / spacing**3))
    water = fill_box(lo, hi, n, spacing, rng)
    parts, mats, inst, inv = [water], [np.full(n, FLUID)], [np.full(n, -1)], [np.ones(n)]
    lat = cube_lattice(cube_size, spacing)
    for k in range(cubes):
        x = -size[0] / 4 + k * size[0] / 2
        parts.append(lat + [x, 0.0, WALL + fill_height + cube_size / 2 + spacing])
        mats.append(np.full(len(lat), RIGID))
        inst.append(np.full(len(lat), k))
        inv.append(np.full(len(lat), 1 / density_ratio))
    ctrl = StaticController(np.stack([np.eye(3)] * 2), np.zeros((2, 3)))
    return Scene(
        "Tank",
        "test",
        spacing,
        np.concatenate(parts),
        np.concatenate(mats),
        np.concatenate(inst),
        np.concatenate(inv),
        ["table", "container"],
        boxes,
        np.zeros((0, 3)),
        np.zeros(0, int),
        ctrl,
        [],
    )


def run_static(p, scene, seconds, frames=10):
    solver = ParticleSolver(
        dataclasses.replace(solver_settings(p, "FluidCubeShake"), spacing=scene.spacing),
        max_particles=len(scene.positions),
        max_bodies=4,
        max_boxes=10,
        max_shapes=3,
        domain_lo=(-1.5, -1.5, 0.0),
        domain_hi=(1.5, 1.5, 2.0),
    )
    return simulate(scene, solver, frames, seconds / (frames - 1), 0.0, p), solver


@pytest.fixture(scope="module")
def settled_tank(taichi_cpu, params):
    p = at_scale(params, particle_count_scale=0.25)
    s = 0.06
    scene = tank(p, s, (0.9, 0.9, 0.8), fill_height=0.4)
    traj, solver = run_static(p, scene, seconds=1.5)
    return p, scene, traj, solver


def test_settled_fluid_density_within_5_percent(settled_tank):
    p, scene, traj, solver = settled_tank
    x = traj.positions[-1].astype(np.float64)
    h = solver.h
    # SPH density from the positions alone (the solver's poly6 and rest density).
    pairs = cKDTree(x).query_pairs(h, output_type="ndarray")
    r2 = np.sum((x[pairs[:, 0]] - x[pairs[:, 1]]) ** 2, axis=1)
    w = solver.poly6_c * (h * h - r2) ** 3
    rho = np.full(len(x), solver._poly6_np(0.0))
    np.add.at(rho, pairs[:, 0], w)
    np.add.at(rho, pairs[:, 1], w)
    rho /= solver.rho0
    top = np.quantile(x[:, 2], 0.99)
    inner = (
        (np.abs(x[:, 0]) < 0.45 - WALL - h)
        & (np.abs(x[:, 1]) < 0.45 - WALL - h)
        & (x[:, 2] > WALL + h)
        & (x[:, 2] < top - h)
    )
    assert inner.sum() > 50
    assert abs(rho[inner].mean() - 1) < 0.05, rho[inner].mean()
    # And macroscopically: the water fills the volume its particles own.
    inner_area = (0.9 - 2 * WALL) ** 2
    height = (x[:, 2].max() + 0.5 * scene.spacing) - WALL
    assert abs(height * inner_area / (len(x) * scene.spacing**3) - 1) < 0.05


def test_settled_fluid_is_at_rest(settled_tank):
    _, _, traj, _ = settled_tank
    v = np.linalg.norm(traj.positions[-1] - traj.positions[-2], axis=1) / (1.5 / 9)
    assert np.median(v) < 0.05


def test_static_full_container_loses_no_water(taichi_cpu, params):
    p = params
    size = (0.9, 0.9, 0.6)
    scene = tank(p, 0.07, size, fill_height=0.5)  # 88% of the inner height
    traj, _ = run_static(p, scene, seconds=2.0)
    pose = np.eye(4)
    inside = in_open_box_interior(traj.positions[-1], size, WALL, pose)
    assert 1 - inside.mean() < 0.005
    assert not in_boxes(traj.positions[-1], scene.boxes, traj.shape_poses[-1]).any()


def test_cubes_float_and_stay_rigid(taichi_cpu, params):
    p = params
    scene = tank(p, 0.06, (1.3, 0.9, 0.8), fill_height=0.4, cubes=2, cube_size=0.3)
    traj, _ = run_static(p, scene, seconds=2.0)
    x = traj.positions[-1]
    water = x[scene.material == FLUID]
    for k in range(2):
        cube = x[scene.instance == k]
        c = cube.mean(0)
        near = np.linalg.norm(water[:, :2] - c[:2], axis=1) < 0.4
        assert c[2] > water[near, 2].mean(), (k, c, water[near, 2].mean())
        assert rigidity_error(traj.positions, scene.instance, k) < 0.01


@pytest.fixture(scope="module")
def scene_runs(taichi_cpu, params):
    """One tiny trajectory of every scene (two for FluidCubeShake: Env1 and Extrapolate),
    2 s long whatever the tiny scale's frame count: the push needs that long to move grains."""
    params = dataclasses.replace(params, scales={**params.scales, "tiny": dataclasses.replace(
        params.scales["tiny"], frames_per_trajectory=20)})  # fmt: skip
    runs = {}
    for scene, setting in [("FluidPour", "Env1"), ("FluidCubeShake", "Extrapolate"), ("GranularPush", "Env1")]:
        solver = make_solver(params, scene)
        runs[scene] = simulate_trajectory(params, scene, setting, 0, solver)
    return runs


@pytest.mark.parametrize("scene", ["FluidPour", "FluidCubeShake", "GranularPush"])
def test_no_particle_in_walls_below_table_or_nan(scene_runs, scene):
    traj = scene_runs[scene]
    assert np.isfinite(traj.positions).all() and np.isfinite(traj.shape_points).all()
    r = traj.attrs["particle_radius"]
    assert traj.positions[..., 2].min() > 0.99 * r
    for f in range(len(traj.positions)):
        assert not in_boxes(traj.positions[f], traj.boxes, traj.shape_poses[f]).any(), f


def test_shaken_cubes_stay_rigid(scene_runs):
    traj = scene_runs["FluidCubeShake"]
    for k in np.unique(traj.instance[traj.instance >= 0]):
        assert rigidity_error(traj.positions, traj.instance, k) < 0.01


def test_push_moves_granular_and_keeps_count(scene_runs):
    traj = scene_runs["GranularPush"]
    g = traj.positions[:, traj.material == GRANULAR]
    assert g.shape[1] == traj.positions.shape[1] == traj.attrs["granular_particles"]
    moved = np.linalg.norm(g[-1] - g[0], axis=1)
    assert (moved > 2 * traj.attrs["particle_spacing"]).sum() > 0.05 * g.shape[1]


def repose_angle_deg(x: np.ndarray, spacing: float) -> float:
    """Slope of a heap's flank: the surface height against radial distance, fitted
    between 20% and 80% of the heap's height."""
    c = x[:, :2].mean(0)
    r = np.linalg.norm(x[:, :2] - c, axis=1)
    edges = np.arange(0, r.max() + spacing, spacing)
    k = np.digitize(r, edges)
    rs, zs = [], []
    for b in np.unique(k):
        sel = k == b
        if sel.sum() >= 3:
            rs.append(r[sel].mean())
            zs.append(x[sel, 2].max())
    rs, zs = np.array(rs), np.array(zs)
    top = zs.max()
    flank = (zs > 0.2 * top) & (zs < 0.8 * top)
    slope = np.polyfit(rs[flank], zs[flank], 1)[0]
    return math.degrees(math.atan(-slope))


def test_granular_pile_settles_to_angle_of_repose(taichi_cpu, params):
    p = at_scale(params, particle_count_scale=0.25)
    s = 0.08
    rng = np.random.default_rng(1)
    n = 2500
    width = (n * s**3 / 1.6) ** (1 / 3)  # a column 1.6 times as tall as it is wide
    col = fill_box(np.array([-width / 2, -width / 2, s / 2]), np.array([width / 2, width / 2, 10.0]), n, s, rng)
    col += rng.uniform(-0.15, 0.15, col.shape) * s
    col[:, 2] = np.maximum(col[:, 2], s / 2)
    ctrl = StaticController(np.eye(3)[None], np.zeros((1, 3)))
    scene = Scene(
        "Heap",
        "test",
        s,
        col,
        np.full(n, GRANULAR),
        np.full(n, -1),
        np.ones(n),
        ["table"],
        np.zeros((0, 7)),
        np.zeros((0, 3)),
        np.zeros(0, int),
        ctrl,
        [],
    )
    solver = ParticleSolver(
        dataclasses.replace(solver_settings(p, "GranularPush"), spacing=s),
        n,
        1,
        1,
        1,
        (-2.0, -2.0, 0.0),
        (2.0, 2.0, 2.5),
        fluid=False,
    )
    traj = simulate(scene, solver, 6, 0.5, 0.0, p)
    x = traj.positions[-1]
    v = np.linalg.norm(traj.positions[-1] - traj.positions[-2], axis=1) / 0.5
    assert np.median(v) < 0.05  # settled
    angle = repose_angle_deg(x, s)
    assert 20 <= angle <= 45, angle


def test_tilting_cup_pours_from_its_rim_into_the_container(taichi_cpu, params):
    from intphys.sim.scenes import PourController, build_fluid_pour

    rng = np.random.default_rng(3)
    scene = build_fluid_pour(params, "Env1", rng)
    c = scene.controller
    # Upright while settling, then tilt to 110 degrees over 0.8 s and hold.
    scene.controller = PourController(c.lip, scene.attrs["cup_size_xyz"], 0.3, [(1.1, math.radians(110))])
    solver = make_solver(params, "FluidPour")
    traj = simulate(scene, solver, 13, 0.25, 0.3, params)
    cup_size = scene.attrs["cup_size_xyz"]
    container = scene.attrs["container_size_xyz"]
    x = traj.positions
    in_cup0 = in_open_box_interior(x[0], cup_size, WALL, traj.shape_poses[0][2])
    assert in_cup0.all()  # the water starts in the cup
    in_container = in_open_box_interior(x[-1], container, WALL, traj.shape_poses[-1][1])
    assert in_container.mean() > 0.6, in_container.mean()
    for f in range(len(x)):
        assert not in_boxes(x[f], traj.boxes, traj.shape_poses[f]).any(), f


class _Lowering(StaticController):
    """A board that comes down onto the table over one second."""

    def poses(self, t):
        R, tr = super().poses(t)
        tr[1, 2] = max(0.0, 0.5 * (1.0 - t))
        return R, tr


def test_board_lowered_onto_grains_squeezes_them_out(taichi_cpu, params):
    s = 0.08
    rng = np.random.default_rng(0)
    grains = np.column_stack([rng.uniform(-0.2, 0.2, 30), rng.uniform(-0.03, 0.03, 30), np.full(30, s / 2)])
    board = np.array([[1, 0.0, 0.0, 0.2, 0.3, 0.03, 0.2]])
    ctrl = _Lowering(np.stack([np.eye(3)] * 2), np.zeros((2, 3)))
    scene = Scene(
        "Board",
        "test",
        s,
        grains,
        np.full(30, GRANULAR),
        np.full(30, -1),
        np.ones(30),
        ["table", "pusher"],
        board,
        np.zeros((0, 3)),
        np.zeros(0, int),
        ctrl,
        [],
    )
    solver = ParticleSolver(
        dataclasses.replace(solver_settings(params, "GranularPush"), spacing=s),
        30,
        1,
        1,
        2,
        (-1.0, -1.0, 0.0),
        (1.0, 1.0, 1.0),
        fluid=False,
    )
    traj = simulate(scene, solver, 61, 1 / 40, 0.0, params)  # frames close enough to catch a pinch
    for f in range(len(traj.positions)):
        assert not in_boxes(traj.positions[f], board, traj.shape_poses[f]).any(), f
    assert traj.positions[..., 2].min() > 0.99 * s / 2


def test_robot_frame_round_trip():
    from intphys.sim.scenes import robot_to_world, world_to_robot

    origin = (-10.41, -10.5, 0.0)
    p_cm = np.array([-20.0, 50.0, 3.0])
    w = robot_to_world(p_cm, origin, 25.0)
    np.testing.assert_allclose(world_to_robot(w, origin, 25.0), p_cm)
    assert w[2] == pytest.approx((50.0 + 10.5) / 25.0)  # the robot's y is the world's height


class _RotatedSlide(StaticController):
    """A board turned about z (as a planned push turns it) sliding through grains that
    rest on the table; float32 round-off then puts its faces a hair off the table."""

    def poses(self, t):
        R, tr = super().poses(t)
        a = 0.37
        R[1] = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        tr[1] = np.array([-np.sin(a), np.cos(a), 0.0]) * (0.6 - 1.0 * t)
        return R, tr


def test_board_pushing_grains_on_the_table_never_launches_them(taichi_cpu, params):
    # A grain met by the board's side face used to be "squeezed out" through its top
    # (a rounding error read as "under the table"), and flew off at the speed limit.
    s = 0.08
    rng = np.random.default_rng(1)
    n = 60
    grains = np.column_stack([rng.uniform(-0.25, 0.25, n), rng.uniform(-0.25, 0.25, n), np.full(n, s / 2)])
    board = np.array([[1, 0.0, 0.0, 0.2, 0.3, 0.03, 0.2]])
    ctrl = _RotatedSlide(np.stack([np.eye(3)] * 2), np.zeros((2, 3)))
    scene = Scene(
        "Board", "test", s, grains, np.full(n, GRANULAR), np.full(n, -1), np.ones(n), ["table", "pusher"],
        board, np.zeros((0, 3)), np.zeros(0, int), ctrl, [],
    )  # fmt: skip
    solver = ParticleSolver(
        dataclasses.replace(solver_settings(params, "GranularPush"), spacing=s),
        n, 1, 1, 2, (-1.5, -1.5, 0.0), (1.5, 1.5, 1.5), fluid=False,
    )  # fmt: skip
    traj = simulate(scene, solver, 31, 1 / 24, 0.0, params)
    top = 0.4 + s  # the board's top face, plus one grain
    assert traj.positions[..., 2].max() < top, traj.positions[..., 2].max()
    moved = np.linalg.norm(traj.positions[-1] - traj.positions[0], axis=1)
    assert (moved > s).sum() > 5  # the board did reach and push grains
