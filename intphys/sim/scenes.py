"""Scene builders: initial particles, kinematic shapes and random action policies.

Each builder turns one row of the paper's scene table (a setting) into a ``Scene``:
particles in their initial state, the shapes as oriented boxes in their own frames,
and a controller that gives every shape's pose and the action at any time. Shapes are
thin-walled open boxes (cup, containers) or a board (pusher); the table is the plane
z = 0 and is handled by the solver itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from intphys.config import (
    FluidCubeShakeScene,
    FluidPourScene,
    GranularPushScene,
    Params,
    scaled_spacing,
)
from intphys.sim.solver import FLUID, GRANULAR, RIGID


@dataclass
class Scene:
    """Everything the runner needs to simulate one trajectory."""

    name: str
    setting: str
    spacing: float
    positions: np.ndarray  # (N, 3) float64
    material: np.ndarray  # (N,) int: FLUID / RIGID / GRANULAR
    instance: np.ndarray  # (N,) int: rigid body index, -1 otherwise
    inv_mass: np.ndarray  # (N,) relative to a fluid particle
    shape_names: list[str]  # shape 0 is always the table
    boxes: np.ndarray  # (B, 7): shape index, centre xyz, half extents xyz (shape frame)
    shape_points: np.ndarray  # (M, 3) surface samples in their shape's frame
    shape_point_index: np.ndarray  # (M,) shape of each sample
    controller: Controller
    action_names: list[str]
    attrs: dict = field(default_factory=dict)  # setting values etc., stored with the trajectory


class Controller:
    """Kinematics of the shapes. A policy that plans from the particles (the pusher)
    sets ``plan_time``: from then on ``observe`` is called with the particles until it
    has planned and moved ``plan_time`` on; ``poses`` and ``action`` are functions of
    time over what has been planned."""

    n_shapes: int
    plan_time: float = math.inf

    def observe(self, t: float, positions: np.ndarray) -> None:
        """Plan from the particles at time t (only called once t >= plan_time)."""

    def poses(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Rotation (S, 3, 3) and translation (S, 3) of every shape at time t."""
        raise NotImplementedError

    def action(self, t: float) -> np.ndarray:
        raise NotImplementedError


class StaticController(Controller):
    """Shapes that never move (tests, and settling)."""

    def __init__(self, R: np.ndarray, t: np.ndarray, n_actions: int = 0):
        self.n_shapes = len(t)
        self.R, self.t, self.n_actions = R, t, n_actions

    def poses(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        return self.R.copy(), self.t.copy()

    def action(self, t: float) -> np.ndarray:
        return np.zeros(self.n_actions)


# --- geometry helpers -------------------------------------------------------------------
def rot_y(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(phi: float) -> np.ndarray:
    c, s = math.cos(phi), math.sin(phi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def open_box(shape: int, size: tuple[float, float, float], t: float) -> np.ndarray:
    """An open-topped box of outer ``size`` and wall thickness ``t``, its frame's origin at
    the centre of the outer bottom face. Rows: shape, centre, half extents."""
    x, y, z = size
    wall_z, wall_h = 0.5 * (t + z), 0.5 * (z - t)
    rows = [
        (0.0, 0.0, 0.5 * t, 0.5 * x, 0.5 * y, 0.5 * t),  # bottom
        (0.5 * (x - t), 0.0, wall_z, 0.5 * t, 0.5 * y, wall_h),  # +x
        (-0.5 * (x - t), 0.0, wall_z, 0.5 * t, 0.5 * y, wall_h),  # -x
        (0.0, 0.5 * (y - t), wall_z, 0.5 * x - t, 0.5 * t, wall_h),  # +y
        (0.0, -0.5 * (y - t), wall_z, 0.5 * x - t, 0.5 * t, wall_h),  # -y
    ]
    return np.array([(shape, *r) for r in rows], dtype=np.float64)


def box_surface_points(boxes: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Points on the six faces of every box, about ``spacing`` apart, in shape frames."""
    pts, idx = [], []
    for row in boxes:
        shape, c, h = int(row[0]), row[1:4], row[4:7]
        for axis in range(3):
            u, v = [a for a in range(3) if a != axis]
            nu = max(int(math.ceil(2 * h[u] / spacing)), 1) + 1
            nv = max(int(math.ceil(2 * h[v] / spacing)), 1) + 1
            gu, gv = np.meshgrid(np.linspace(-h[u], h[u], nu), np.linspace(-h[v], h[v], nv), indexing="ij")
            for side in (-1.0, 1.0):
                face = np.zeros((gu.size, 3))
                face[:, u], face[:, v], face[:, axis] = gu.ravel(), gv.ravel(), side * h[axis]
                pts.append(face + c)
                idx.append(np.full(gu.size, shape))
    return np.concatenate(pts), np.concatenate(idx)


def table_points(size_xy: tuple[float, float], spacing: float) -> np.ndarray:
    nx = int(round(size_xy[0] / spacing)) + 1
    ny = int(round(size_xy[1] / spacing)) + 1
    gx, gy = np.meshgrid(
        np.linspace(-size_xy[0] / 2, size_xy[0] / 2, nx),
        np.linspace(-size_xy[1] / 2, size_xy[1] / 2, ny),
        indexing="ij",
    )
    return np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], -1)


def shape_samples(p: Params, table_size_xy: tuple[float, float], boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Surface points of the table (shape 0) and of every box, with each point's shape."""
    spts, sidx = box_surface_points(boxes, p.simulate.shape_point_spacing)
    tpts = table_points(table_size_xy, p.simulate.table_point_spacing)
    return np.concatenate([tpts, spts]), np.concatenate([np.zeros(len(tpts), int), sidx])


def fill_box(lo: np.ndarray, hi: np.ndarray, count: int, spacing: float, rng: np.random.Generator) -> np.ndarray:
    """``count`` particles at rest density filling the box [lo, hi] from its bottom.

    The lateral lattice step is stretched to fit the box exactly and the layer step set so
    each particle still owns spacing^3 of volume; a small jitter breaks the symmetry."""
    ext = hi - lo
    nx = max(int(round(ext[0] / spacing)), 1)
    ny = max(int(round(ext[1] / spacing)), 1)
    sx, sy = ext[0] / nx, ext[1] / ny
    sz = spacing**3 / (sx * sy)
    layers = int(math.ceil(count / (nx * ny)))
    ix, iy, iz = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(layers), indexing="ij")
    order = np.lexsort((ix.ravel(), iy.ravel(), iz.ravel()))  # fill layer by layer
    grid = np.stack([ix.ravel(), iy.ravel(), iz.ravel()], -1)[order][:count]
    pts = lo + (grid + 0.5) * np.array([sx, sy, sz])
    return pts + rng.uniform(-0.05, 0.05, pts.shape) * spacing


def cube_lattice(size: float, spacing: float) -> np.ndarray:
    n = max(int(round(size / spacing)), 2)
    g = (np.arange(n) - (n - 1) / 2) * spacing
    return np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)


def smoothstep(u: float) -> float:
    u = min(max(u, 0.0), 1.0)
    return u * u * (3.0 - 2.0 * u)


def robot_to_world(p_cm: np.ndarray, origin_cm: tuple[float, float, float], cm_per_unit: float) -> np.ndarray:
    """The paper's robot frame (cm, y up) to the world frame (units, z up)."""
    d = (np.asarray(p_cm, float) - np.asarray(origin_cm)) / cm_per_unit
    return np.array([d[0], d[2], d[1]])


def world_to_robot(p: np.ndarray, origin_cm: tuple[float, float, float], cm_per_unit: float) -> np.ndarray:
    """Inverse of robot_to_world."""
    p = np.asarray(p, float)
    return np.array([p[0], p[2], p[1]]) * cm_per_unit + np.asarray(origin_cm)


# --- FluidPour ----------------------------------------------------------------------------
class PourController(Controller):
    """The cup tilts back and forth about world y, pivoting on its pouring lip (the
    middle of its top +x edge), which stays at its random position: water leaves over
    the lip instead of being flung from a swinging rim."""

    def __init__(
        self,
        lip: np.ndarray,
        cup_size: tuple[float, float, float],
        start: float,
        knots: list[tuple[float, float]],
        container_xy: tuple[float, float] = (0.0, 0.0),
    ):
        self.n_shapes = 3
        self.container_xy = container_xy
        self.lip = np.asarray(lip, float)
        self.lip_local = np.array([0.5 * cup_size[0], 0.0, cup_size[2]])  # in the cup's frame
        self.start = start
        self.knots = knots  # (time, angle) after start; smoothstep between knots

    def tilt(self, t: float) -> float:
        prev_t, prev_a = self.start, 0.0
        for kt, ka in self.knots:
            if t < kt:
                return prev_a + (ka - prev_a) * smoothstep((t - prev_t) / (kt - prev_t))
            prev_t, prev_a = kt, ka
        return prev_a

    def poses(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        R = np.stack([np.eye(3)] * 3)
        tr = np.zeros((3, 3))
        tr[1, :2] = self.container_xy
        R[2] = rot_y(self.tilt(t))
        tr[2] = self.lip - R[2] @ self.lip_local
        return R, tr

    def action(self, t: float) -> np.ndarray:
        return np.array([*self.lip, self.tilt(t)])


def build_fluid_pour(p: Params, setting: str, rng: np.random.Generator) -> Scene:
    sc: FluidPourScene = p.scenes.FluidPour
    st = sc.settings[setting]
    scale = p.scale_params
    s = scaled_spacing(sc.particle_spacing, scale.particle_count_scale)
    t = p.simulate.wall_thickness
    n_water = max(int(round(st.water_particles * scale.particle_count_scale)), 1)
    a = sc.actions
    cm = p.units.cm_per_unit
    lip = robot_to_world(
        np.array([rng.uniform(*a.cup_x_cm), rng.uniform(*a.cup_y_cm), rng.uniform(*a.cup_z_cm)]), sc.robot_origin_cm, cm
    )
    cup = st.cup_size_xyz
    boxes = np.concatenate([open_box(1, st.container_size_xyz, t), open_box(2, cup, t)])
    # Water starts in the upright cup: its frame's origin is the outer bottom centre.
    bottom = lip - np.array([0.5 * cup[0], 0.0, cup[2]])
    lo = bottom + np.array([-0.5 * cup[0] + t, -0.5 * cup[1] + t, t])
    hi = bottom + np.array([0.5 * cup[0] - t, 0.5 * cup[1] - t, cup[2]])
    water = fill_box(lo, hi, n_water, s, rng)

    # Random back-and-forth tilting: each forward move tilts further by a random step,
    # each backward move returns part of the way, so the water pours out in bouts.
    lo_deg, hi_deg = a.tilt_deg
    span = hi_deg - lo_deg
    knots, time, angle = [], sc.settle_s, lo_deg
    end = sc.settle_s + scale.frames_per_trajectory * scale.frame_dt_s + 1.0
    forward = True
    while time < end:
        time += rng.uniform(*a.tilt_segment_s)
        if forward:
            angle = min(hi_deg, angle + rng.uniform(0.3, 0.6) * span)
        else:
            angle = max(lo_deg, angle - rng.uniform(0.05, 0.2) * span)
        knots.append((time, math.radians(angle)))
        forward = not forward
    ctrl = PourController(lip, cup, sc.settle_s, knots, container_xy=sc.container_centre_xy)
    shape_points, shape_index = shape_samples(p, sc.table_size_xy, boxes)
    n = len(water)
    return Scene(
        name="FluidPour",
        setting=setting,
        spacing=s,
        positions=water,
        material=np.full(n, FLUID),
        instance=np.full(n, -1),
        inv_mass=np.ones(n),
        shape_names=["table", "container", "cup"],
        boxes=boxes,
        shape_points=shape_points,
        shape_point_index=shape_index,
        controller=ctrl,
        action_names=["lip_x", "lip_y", "lip_z", "tilt_rad"],
        attrs={"cup_size_xyz": list(cup), "container_size_xyz": list(st.container_size_xyz), "water_particles": n},
    )


# --- FluidCubeShake -------------------------------------------------------------------------
class ShakeController(Controller):
    """The container follows a C1 Catmull-Rom curve through random waypoints in x-y."""

    def __init__(self, times: np.ndarray, points: np.ndarray, lo: np.ndarray, hi: np.ndarray):
        self.n_shapes = 2
        self.times, self.points, self.lo, self.hi = times, points, lo, hi
        tang = np.zeros_like(points)
        tang[1:-1] = (points[2:] - points[:-2]) / (times[2:] - times[:-2])[:, None]
        self.tangents = tang

    def position(self, t: float) -> np.ndarray:
        ts, ps, ms = self.times, self.points, self.tangents
        if t <= ts[0]:
            return ps[0].copy()
        if t >= ts[-1]:
            return ps[-1].copy()
        k = int(np.searchsorted(ts, t, side="right")) - 1
        dt = ts[k + 1] - ts[k]
        u = (t - ts[k]) / dt
        h00, h10 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u
        h01, h11 = -2 * u**3 + 3 * u**2, u**3 - u**2
        x = h00 * ps[k] + h10 * dt * ms[k] + h01 * ps[k + 1] + h11 * dt * ms[k + 1]
        return np.clip(x, self.lo, self.hi)

    def poses(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        R = np.stack([np.eye(3)] * 2)
        tr = np.zeros((2, 3))
        tr[1, :2] = self.position(t)
        return R, tr

    def action(self, t: float) -> np.ndarray:
        return self.position(t)


def build_fluid_cube_shake(p: Params, setting: str, rng: np.random.Generator) -> Scene:
    sc: FluidCubeShakeScene = p.scenes.FluidCubeShake
    st = sc.settings[setting]
    scale = p.scale_params
    s = scaled_spacing(sc.particle_spacing, scale.particle_count_scale)
    t = p.simulate.wall_thickness
    a = sc.actions
    cm = p.units.cm_per_unit
    lo_w = robot_to_world(
        np.array([a.container_x_cm[0], a.container_y_cm[0], a.container_z_cm[0]]), sc.robot_origin_cm, cm
    )
    hi_w = robot_to_world(
        np.array([a.container_x_cm[1], a.container_y_cm[1], a.container_z_cm[1]]), sc.robot_origin_cm, cm
    )
    lo, hi = lo_w[:2], hi_w[:2]
    start = rng.uniform(lo, hi)
    size = (*st.container_size_xy, sc.container_height)
    boxes = open_box(1, size, t)

    inner_lo = np.array([start[0] - 0.5 * size[0] + t, start[1] - 0.5 * size[1] + t, t])
    inner_hi = np.array([start[0] + 0.5 * size[0] - t, start[1] + 0.5 * size[1] - t, size[2]])
    n_water = max(int(round(st.water_particles * scale.particle_count_scale)), 1)
    water = fill_box(inner_lo, inner_hi, n_water, s, rng)
    top = water[:, 2].max() + 0.5 * s

    lattice = cube_lattice(sc.cube_size, s)
    half = 0.5 * (lattice.max(0) - lattice.min(0)) + 0.5 * s
    cubes, centres = [], []
    for _ in range(st.cubes):
        for _attempt in range(200):
            c = rng.uniform(inner_lo[:2] + half[:2] + 0.5 * s, inner_hi[:2] - half[:2] - 0.5 * s)
            if all(np.max(np.abs(c - o)) > 2 * half[0] + s for o in centres):
                break
        else:
            raise ValueError(f"{setting}: could not place {st.cubes} cubes of size {sc.cube_size} without overlap")
        centres.append(c)
        cubes.append(lattice + np.array([c[0], c[1], top + half[2] + 0.5 * s]))

    positions = np.concatenate([water, *cubes]) if cubes else water
    n_w, n_c = len(water), len(lattice)
    material = np.concatenate([np.full(n_w, FLUID), np.full(n_c * st.cubes, RIGID)])
    instance = np.concatenate([np.full(n_w, -1), np.repeat(np.arange(st.cubes), n_c)])
    inv_mass = np.concatenate([np.ones(n_w), np.full(n_c * st.cubes, 1.0 / sc.cube_density_ratio)])

    times, pts = [sc.settle_s], [start]
    end = sc.settle_s + scale.frames_per_trajectory * scale.frame_dt_s + 1.0
    step = a.max_step_cm / cm
    while times[-1] < end:
        for _attempt in range(100):
            d = rng.uniform(-1, 1, 2)
            d *= rng.uniform(0.3, 1.0) * step / max(np.linalg.norm(d), 1e-9)
            nxt = pts[-1] + d
            if np.all(nxt >= lo) and np.all(nxt <= hi):
                break
        else:
            nxt = pts[-1].copy()
        times.append(times[-1] + rng.uniform(*a.segment_s))
        pts.append(nxt)
    ctrl = ShakeController(np.array(times), np.array(pts), lo, hi)
    shape_points, shape_index = shape_samples(p, sc.table_size_xy, boxes)
    return Scene(
        name="FluidCubeShake",
        setting=setting,
        spacing=s,
        positions=positions,
        material=material,
        instance=instance,
        inv_mass=inv_mass,
        shape_names=["table", "container"],
        boxes=boxes,
        shape_points=shape_points,
        shape_point_index=shape_index,
        controller=ctrl,
        action_names=["container_x", "container_y"],
        attrs={
            "container_size_xyz": list(size),
            "cubes": st.cubes,
            "cube_particles": n_c,
            "water_particles": n_w,
            "cube_density_ratio": sc.cube_density_ratio,
        },
    )


# --- GranularPush ---------------------------------------------------------------------------
class PushController(Controller):
    """Straight pushes, the board perpendicular to the push; between pushes it lifts,
    travels to the next start and lowers. Each push is planned when the previous one
    ends, from where the material is then: its start lies just outside the material
    along the push line, so the board is never lowered onto the pile."""

    def __init__(
        self,
        p: GranularPushScene,
        board: tuple[float, float, float],
        travel_z: float,
        start: float,
        rng: np.random.Generator,
    ):
        self.n_shapes = 2
        self.p, self.board, self.travel_z, self.rng = p, board, travel_z, rng
        self.segments: list[tuple[float, float, np.ndarray, np.ndarray, float]] = []  # t0, t1, start, end, phi
        self.plan_time = start  # the first push is planned once the pile has settled
        # Parked, lifted, over a corner of the push region while the pile settles.
        self.park = np.array([p.actions.push_region_xy[0], p.actions.push_region_xy[2]])

    def _plan(self, t: float, positions: np.ndarray) -> None:
        a = self.p.actions
        x0, x1, y0, y1 = a.push_region_xy
        centre = positions[:, :2].mean(0)
        for _attempt in range(50):
            phi = self.rng.uniform(0, 2 * math.pi)
            d = np.array([math.cos(phi), math.sin(phi)])
            perp = np.array([-d[1], d[0]])
            rel = positions[:, :2] - centre
            along, across = rel @ d, rel @ perp
            lateral = self.rng.uniform(0.6 * across.min(), 0.6 * across.max())
            # The board's near face starts a clearance behind the rearmost material in its path.
            strip = np.abs(across - lateral) < 0.5 * self.board[0] + 0.2
            rear = along[strip].min() if strip.any() else along.min()
            s0 = centre + perp * lateral + d * (rear - 0.5 * self.board[1] - 0.1)
            e0 = s0 + d * (0.1 + self.rng.uniform(*a.push_length))
            if (
                x0 <= min(s0[0], e0[0])
                and max(s0[0], e0[0]) <= x1
                and y0 <= min(s0[1], e0[1])
                and max(s0[1], e0[1]) <= y1
            ):
                break
        else:
            s0, e0 = np.clip(s0, [x0, y0], [x1, y1]), np.clip(e0, [x0, y0], [x1, y1])
        t0 = t + a.travel_s
        t1 = t0 + np.linalg.norm(e0 - s0) / a.speed_units_per_s
        self.segments.append((t0, t1, s0, e0, self._board_angle(d)))
        self.plan_time = t1

    @staticmethod
    def _board_angle(d: np.ndarray) -> float:
        # The board's local y axis (its thickness) points along the push.
        return math.atan2(d[1], d[0]) - 0.5 * math.pi

    def observe(self, t: float, positions: np.ndarray) -> None:
        while t >= self.plan_time:
            self._plan(self.plan_time, positions)

    def _state(self, t: float) -> tuple[np.ndarray, float, float, np.ndarray]:
        """Board centre xy, angle, bottom height and the current action at time t."""
        segs = self.segments
        if not segs:  # parked above the table while the pile settles
            return self.park, 0.0, self.travel_z, np.zeros(4)
        for k, (t0, t1, s0, e0, phi) in enumerate(segs):
            act = np.array([*s0, *e0])
            if t < t0:  # travelling from the previous push's end (or the park) to this start
                if k == 0:
                    pt1, pe0, pphi = t0 - self.p.actions.travel_s, self.park, 0.0
                else:
                    pt1, pe0, pphi = segs[k - 1][1], segs[k - 1][3], segs[k - 1][4]
                u = (t - pt1) / (t0 - pt1)
                # Up in the first quarter (already up when leaving the park), down in the last.
                z = self.travel_z * smoothstep((1 - u) * 4 if k == 0 else min(u, 1 - u) * 4)
                v = smoothstep((u - 0.25) / 0.5)
                dphi = (phi - pphi + math.pi) % (2 * math.pi) - math.pi
                return pe0 + (s0 - pe0) * v, pphi + dphi * v, z, act
            if t <= t1:
                u = (t - t0) / max(t1 - t0, 1e-9)
                return s0 + (e0 - s0) * u, phi, 0.0, act
        t0, t1, s0, e0, phi = segs[-1]
        return e0, phi, 0.0, np.array([*s0, *e0])

    def poses(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        xy, phi, z, _ = self._state(t)
        R = np.stack([np.eye(3)] * 2)
        tr = np.zeros((2, 3))
        R[1] = rot_z(phi)
        tr[1] = [xy[0], xy[1], z]
        return R, tr

    def action(self, t: float) -> np.ndarray:
        return self._state(t)[3]


def build_granular_push(p: Params, setting: str, rng: np.random.Generator) -> Scene:
    sc: GranularPushScene = p.scenes.GranularPush
    st = sc.settings[setting]
    scale = p.scale_params
    s = scaled_spacing(sc.particle_spacing, scale.particle_count_scale)
    n = max(int(round(st.granular_particles * scale.particle_count_scale)), 1)
    volume = n * s**3
    width = (volume / sc.pile_aspect) ** (1 / 3)
    x0, x1, y0, y1 = sc.pile_region_xy
    centre = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
    lo = np.array([centre[0] - width / 2, centre[1] - width / 2, 0.5 * s])
    hi = np.array([centre[0] + width / 2, centre[1] + width / 2, 0.5 * s + 10 * width])
    grains = fill_box(lo, hi, n, s, rng)
    grains += rng.uniform(-0.15, 0.15, grains.shape) * s  # a loose column, so it collapses
    grains[:, 2] = np.maximum(grains[:, 2], 0.5 * s)
    column_top = float(grains[:, 2].max())
    bw, bt, bh = sc.pusher_size_xyz
    board = (bw * sc.pusher_width_scale, bt, bh)
    boxes = np.array([[1, 0.0, 0.0, 0.5 * board[2], 0.5 * board[0], 0.5 * board[1], 0.5 * board[2]]])
    ctrl = PushController(sc, board, column_top + sc.actions.lift_height, sc.settle_s, rng)
    shape_points, shape_index = shape_samples(p, sc.table_size_xy, boxes)
    return Scene(
        name="GranularPush",
        setting=setting,
        spacing=s,
        positions=grains,
        material=np.full(n, GRANULAR),
        instance=np.full(n, -1),
        inv_mass=np.ones(n),
        shape_names=["table", "pusher"],
        boxes=boxes,
        shape_points=shape_points,
        shape_point_index=shape_index,
        controller=ctrl,
        action_names=["push_start_x", "push_start_y", "push_end_x", "push_end_y"],
        attrs={"granular_particles": n, "pusher_size_xyz": list(board)},
    )


BUILDERS = {
    "FluidPour": build_fluid_pour,
    "FluidCubeShake": build_fluid_cube_shake,
    "GranularPush": build_granular_push,
}


def build_scene(p: Params, scene: str, setting: str, rng: np.random.Generator) -> Scene:
    return BUILDERS[scene](p, setting, rng)


def max_particles(p: Params, scene: str) -> int:
    """The most particles any of the scale's settings can have (fields are sized to it)."""
    sc = p.scenes.get(scene)
    k = p.scale_params.particle_count_scale
    s = scaled_spacing(sc.particle_spacing, k)
    most = 0
    for setting in p.scale_params.settings:
        st = sc.settings[setting]
        if scene == "FluidPour":
            n = round(st.water_particles * k)
        elif scene == "FluidCubeShake":
            n = round(st.water_particles * k) + st.cubes * len(cube_lattice(sc.cube_size, s))
        else:
            n = round(st.granular_particles * k)
        most = max(most, max(int(n), 1))
    return most
