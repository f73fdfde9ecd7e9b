"""Simulating trajectories: solver set-up, the substep loop and the recorded arrays."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from intphys.config import SCENES, Params, scaled_spacing
from intphys.sim.scenes import Scene, build_scene, max_particles
from intphys.sim.solver import ParticleSolver, SolverSettings

log = logging.getLogger(__name__)

MAX_BOXES = 10  # two open boxes of five walls each
MAX_SHAPES = 3


def init_taichi(arch: str = "cpu", threads: int = 1) -> None:
    """Initialise Taichi once per process (the stage or a test fixture calls this)."""
    import taichi as ti

    ti.init(
        arch=ti.gpu if arch == "gpu" else ti.cpu,
        cpu_max_num_threads=threads,
        default_fp=ti.f32,
        random_seed=0,
        log_level=ti.WARN,
        offline_cache=True,
    )


def solver_settings(p: Params, scene: str) -> SolverSettings:
    sp = p.simulate.solver
    s = scaled_spacing(p.scenes.get(scene).particle_spacing, p.scale_params.particle_count_scale)
    return SolverSettings(
        spacing=s,
        gravity=p.units.gravity_units_per_s2,
        iterations=sp.iterations,
        kernel_radius=sp.kernel_radius_spacings,
        lambda_relaxation=sp.lambda_relaxation,
        scorr_k=sp.scorr_k,
        scorr_dq=sp.scorr_dq,
        scorr_n=sp.scorr_n,
        xsph_viscosity=sp.xsph_viscosity,
        cohesion=sp.cohesion,
        solid_density_scale=sp.solid_density_scale,
        contact_distance=sp.contact_distance_spacings,
        friction_static=sp.friction_static,
        friction_kinetic=sp.friction_kinetic,
        shape_friction_static=sp.shape_friction_static,
        shape_friction_kinetic=sp.shape_friction_kinetic,
        sor=sp.sor,
        max_speed=sp.max_speed_units_per_s,
        damping=sp.damping_per_s,
    )


def make_solver(p: Params, scene: str, n_max: int | None = None) -> ParticleSolver:
    """A solver sized for the largest of the scene's settings at this scale."""
    sc = p.scenes.get(scene)
    return ParticleSolver(
        solver_settings(p, scene),
        max_particles=n_max or max_particles(p, scene),
        max_bodies=max(sc.settings[s].cubes for s in sc.settings) if scene == "FluidCubeShake" else 1,
        max_boxes=MAX_BOXES,
        max_shapes=MAX_SHAPES,
        domain_lo=sc.domain_min,
        domain_hi=sc.domain_max,
        fluid=scene != "GranularPush",
    )


def substeps(p: Params, spacing: float, frame_dt: float) -> tuple[int, float]:
    """Substeps per frame and their length: the CFL limit cfl * spacing / max speed."""
    sp = p.simulate.solver
    dt_max = sp.cfl * spacing / sp.max_speed_units_per_s
    n = max(int(math.ceil(frame_dt / dt_max - 1e-9)), 1)
    return n, frame_dt / n


def pose_matrices(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(S, 3, 3), (S, 3) -> (S, 4, 4) world-from-shape transforms."""
    m = np.zeros((len(t), 4, 4))
    m[:, :3, :3], m[:, :3, 3], m[:, 3, 3] = R, t, 1.0
    return m


@dataclass
class Trajectory:
    positions: np.ndarray  # (F, N, 3) float32
    material: np.ndarray  # (N,) int8
    instance: np.ndarray  # (N,) int16
    shape_points: np.ndarray  # (F, M, 3) float32
    shape_point_index: np.ndarray  # (M,) int16
    shape_poses: np.ndarray  # (F, S, 4, 4) float32
    boxes: np.ndarray  # (B, 7) float32
    actions: np.ndarray  # (F, A) float32
    attrs: dict = field(default_factory=dict)

    def as_record(self) -> dict:
        """The arrays under the store's keys, as ``intphys.sim.store.read_trajectory``
        returns them (without the setting and split, which the store adds)."""
        return {
            "particles/position": self.positions,
            "particles/material": self.material,
            "particles/instance": self.instance,
            "shapes/position": self.shape_points,
            "shapes/shape_index": self.shape_point_index,
            "shapes/pose": self.shape_poses,
            "shapes/boxes": self.boxes,
            "actions": self.actions,
            "attrs": dict(self.attrs),
        }


def simulate(
    scene: Scene, solver: ParticleSolver, frames: int, frame_dt: float, settle_s: float, p: Params
) -> Trajectory:
    """Run one scene: settle with the shapes at rest, then record ``frames`` frames."""
    n_sub, dt = substeps(p, scene.spacing, frame_dt)
    n_settle = int(round(settle_s / dt))
    ctrl = scene.controller
    R, tr = ctrl.poses(0.0)
    solver.reset(scene.positions, scene.material, scene.instance, scene.inv_mass, scene.boxes, R, tr)

    n, m = len(scene.positions), len(scene.shape_points)
    positions = np.zeros((frames, n, 3), np.float32)
    shape_pts = np.zeros((frames, m, 3), np.float32)
    poses = np.zeros((frames, ctrl.n_shapes, 4, 4), np.float32)
    actions = np.zeros((frames, len(scene.action_names)), np.float32)
    # Shape k's points move with shape k's pose.
    idx = scene.shape_point_index

    def record(f: int, t: float, x: np.ndarray) -> None:
        if t >= ctrl.plan_time:
            ctrl.observe(t, x)
        Rf, tf = ctrl.poses(t)
        positions[f] = x
        shape_pts[f] = np.einsum("mij,mj->mi", Rf[idx], scene.shape_points) + tf[idx]
        poses[f] = pose_matrices(Rf, tf)
        actions[f] = ctrl.action(t)

    total = n_settle + (frames - 1) * n_sub
    for step in range(total):
        if step >= n_settle and (step - n_settle) % n_sub == 0:
            record((step - n_settle) // n_sub, step * dt, solver.positions())
        t0 = step * dt
        if t0 >= ctrl.plan_time:  # only a planning policy reads the particles back
            ctrl.observe(t0, solver.positions())
        solver.set_shape_poses(*ctrl.poses(t0 + dt))
        solver.step(dt)
    record(frames - 1, total * dt, solver.positions())
    if not np.isfinite(positions).all():
        raise FloatingPointError(f"{scene.name} {scene.setting}: the simulation produced non-finite positions")
    attrs = {
        **scene.attrs,
        "particle_spacing": scene.spacing,
        "particle_radius": 0.5 * scene.spacing,
        "substeps_per_frame": n_sub,
        "solver_iterations": solver.settings.iterations,
        "shape_names": scene.shape_names,
        "action_names": scene.action_names,
        "neighbor_overflow": int(solver.overflow[None]),
    }
    return Trajectory(
        positions=positions,
        material=scene.material.astype(np.int8),
        instance=scene.instance.astype(np.int16),
        shape_points=shape_pts,
        shape_point_index=idx.astype(np.int16),
        shape_poses=poses,
        boxes=scene.boxes.astype(np.float32),
        actions=actions,
        attrs=attrs,
    )


def trajectory_seed(p: Params, scene: str, traj_id: int) -> np.random.SeedSequence:
    return np.random.SeedSequence([p.seed, SCENES.index(scene), traj_id])


def simulate_trajectory(p: Params, scene: str, setting: str, traj_id: int, solver: ParticleSolver) -> Trajectory:
    rng = np.random.default_rng(trajectory_seed(p, scene, traj_id))
    sc = build_scene(p, scene, setting, rng)
    sp = p.scale_params
    return simulate(sc, solver, sp.frames_per_trajectory, sp.frame_dt_s, p.scenes.get(scene).settle_s, p)


def plan_trajectories(p: Params, scene: str) -> list[tuple[int, str, str]]:
    """(id, setting, split) for every trajectory of the scene at this scale.

    Trajectories are numbered setting by setting; within each Env setting a seeded
    permutation puts train_fraction of them (at least one test when there are two or
    more) in train. Extrapolate is test only, with split 'extrapolate'."""
    sp = p.scale_params
    rng = np.random.default_rng(np.random.SeedSequence([p.seed, SCENES.index(scene), 10**6]))
    out: list[tuple[int, str, str]] = []
    for setting in sp.settings:
        n = sp.trajectories_per_setting
        if setting == "Extrapolate":
            splits = ["extrapolate"] * n
        else:
            n_train = int(round(p.split.train_fraction * n))
            if n >= 2:
                n_train = min(max(n_train, 1), n - 1)
            order = rng.permutation(n)
            splits = ["train" if order[i] < n_train else "test" for i in range(n)]
        for split in splits:
            out.append((len(out), setting, split))
    return out
