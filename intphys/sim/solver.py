"""A unified position-based particle solver in Taichi, in the spirit of NVIDIA FleX.

One particle system holds every material (Macklin et al. 2014, "Unified Particle
Physics for Real-Time Applications"):

* fluid: position-based fluids (Macklin & Mueller 2013, "PBF"): a density constraint
  per particle (eq. 1-11), artificial pressure ``s_corr`` against clumping (eq. 13-14),
  XSPH viscosity (eq. 17) and Akinci-style cohesion;
* rigid bodies: particle lattices projected onto a rigid motion by shape matching
  (Mueller et al. 2005); two-way coupled with the fluid because rigid particles take
  part in the fluid density constraint with a mass-weighted correction, so a body
  lighter than the fluid floats (Macklin 2014, sec. 7.1);
* granular: contact constraints between particles with position-based static and
  kinetic friction (Macklin 2014, sec. 6.1);
* kinematic shapes (cup, container, pusher) made of oriented boxes, and the table
  plane z = 0; particles are projected out of them with friction.

Every neighbour sum is a *gather* over a neighbour list that is built in a fixed
order, and rigid-body sums run serially per body, so a run is bit-repeatable for a
given thread count and input, with no atomics on floats.
"""

import math
from dataclasses import dataclass

import numpy as np
import taichi as ti

FLUID, RIGID, GRANULAR = 0, 1, 2


@dataclass(frozen=True)
class SolverSettings:
    """Numerical settings of the solver; lengths are derived from ``spacing``."""

    spacing: float  # rest distance between particle centres (scene units)
    gravity: float  # units / s^2, pointing along -z
    iterations: int  # constraint iterations per substep
    kernel_radius: float  # SPH support h, in multiples of the spacing
    lambda_relaxation: float  # CFM epsilon of PBF eq. 11, relative to the rest stiffness
    scorr_k: float  # artificial pressure strength (PBF eq. 13), relative to the rest lambda
    scorr_dq: float  # delta-q of PBF eq. 13, in multiples of h
    scorr_n: int  # exponent of PBF eq. 13
    xsph_viscosity: float  # c of PBF eq. 17 (fraction of neighbour velocity mixed in)
    cohesion: float  # cohesion acceleration at its kernel's peak, in multiples of |g|
    solid_density_scale: float  # weight of solid particles in the fluid density (unified, sec. 7.1)
    contact_distance: float  # min distance between solid particles, multiples of spacing
    friction_static: float  # particle-particle (granular, rigid)
    friction_kinetic: float
    shape_friction_static: float  # particle-shape and particle-table, for granular / rigid
    shape_friction_kinetic: float
    sor: float  # successive over-relaxation of averaged contact corrections
    max_speed: float  # units / s; velocities are clamped so a substep never tunnels
    damping: float  # fraction of velocity removed per second (air drag)


@ti.data_oriented
class ParticleSolver:
    """Fields are allocated once at their maximum size; a reset only fills them."""

    def __init__(
        self,
        settings: SolverSettings,
        max_particles: int,
        max_bodies: int,
        max_boxes: int,
        max_shapes: int,
        domain_lo: tuple[float, float, float],
        domain_hi: tuple[float, float, float],
        fluid: bool = True,
        max_neighbors: int = 64,
    ) -> None:
        self.settings = s = settings
        self.max_particles = max_particles
        self.max_neighbors = max_neighbors
        self.radius = 0.5 * s.spacing
        self.h = s.kernel_radius * s.spacing
        self.contact = s.contact_distance * s.spacing
        # Neighbours must cover the SPH support and, with a margin for motion within the
        # substep, the contact distance.
        self.search = max(self.h, 1.25 * self.contact) if fluid else 1.25 * self.contact
        self.domain_lo = np.asarray(domain_lo, dtype=np.float64)
        self.domain_hi = np.asarray(domain_hi, dtype=np.float64)
        self.cell_size = self.search
        dims = np.maximum(np.ceil((self.domain_hi - self.domain_lo) / self.cell_size), 1)
        self.grid_dims = tuple(int(d) for d in dims)

        self.poly6_c = 315.0 / (64.0 * math.pi * self.h**9)
        self.spiky_c = -45.0 / (math.pi * self.h**6)
        self.rho0 = self._lattice_density()
        self.rest_stiffness = self._lattice_stiffness()
        self.poly6_dq = self._poly6_np((s.scorr_dq * self.h) ** 2)
        # Akinci et al. 2013 cohesion spline, normalised to a peak of 1 (at r = h/2).
        self.coh_norm = 1.0 / self._akinci_np(0.5 * self.h)
        # Walls and the table enter the fluid density as a continuation of the rest
        # lattice beyond their surface (tabulated over the distance d to the surface);
        # without it particles pack against walls at twice their rest density.
        self.n_wall_table = 64
        psi, dpsi = self._wall_tables(self.n_wall_table)
        self.wall_psi = ti.field(ti.f32, self.n_wall_table + 1)
        self.wall_dpsi = ti.field(ti.f32, self.n_wall_table + 1)
        self.wall_psi.from_numpy(psi.astype(np.float32))
        self.wall_dpsi.from_numpy(dpsi.astype(np.float32))

        n = max_particles
        self.x = ti.Vector.field(3, ti.f32, n)  # positions at the start of a substep
        self.p = ti.Vector.field(3, ti.f32, n)  # predicted positions
        self.v = ti.Vector.field(3, ti.f32, n)
        self.dp = ti.Vector.field(3, ti.f32, n)
        self.dv = ti.Vector.field(3, ti.f32, n)
        self.q = ti.Vector.field(3, ti.f32, n)  # rest offset from its body's centre
        self.material = ti.field(ti.i32, n)
        self.body = ti.field(ti.i32, n)
        self.inv_mass = ti.field(ti.f32, n)
        self.lam = ti.field(ti.f32, n)
        self.grad_wall = ti.Vector.field(3, ti.f32, n)  # wall part of grad_i C_i
        self.nbr = ti.field(ti.i32, (n, max_neighbors))
        self.nbr_count = ti.field(ti.i32, n)
        # A counting sort of the particles by cell (z fastest), so the three cells along
        # z of every (dx, dy) column are one contiguous run of the sorted array.
        self.n_cells = int(np.prod(self.grid_dims))
        self.cell_count = ti.field(ti.i32, self.n_cells)
        self.cell_start = ti.field(ti.i32, self.n_cells + 1)
        self.particle_cell = ti.field(ti.i32, n)
        self.sorted_ids = ti.field(ti.i32, n)
        self.sorted_p = ti.Vector.field(3, ti.f32, n)  # positions in sorted order: runs stream
        self.cell_range = ti.field(ti.i32, 2)  # the lowest and highest occupied linear cell
        self.overflow = ti.field(ti.i32, ())  # neighbours that did not fit

        self.body_start = ti.field(ti.i32, max(max_bodies, 1))
        self.body_size = ti.field(ti.i32, max(max_bodies, 1))

        nb = max(max_boxes, 1)
        ns = max(max_shapes, 1)
        self.box_center = ti.Vector.field(3, ti.f32, nb)
        self.box_half = ti.Vector.field(3, ti.f32, nb)
        self.shape_R = ti.Matrix.field(3, 3, ti.f32, ns)
        self.shape_t = ti.Vector.field(3, ti.f32, ns)
        self.shape_R_prev = ti.Matrix.field(3, 3, ti.f32, ns)
        self.shape_t_prev = ti.Vector.field(3, ti.f32, ns)
        # A sphere around each shape's boxes (world frame, current pose): particles
        # farther than its radius plus the SPH support skip the shape's boxes.
        self.shape_centre = ti.Vector.field(3, ti.f32, ns)
        self.shape_radius = ti.field(ti.f32, ns)
        self.shape_box_start = ti.field(ti.i32, ns)  # each shape's boxes are contiguous
        self.shape_box_count = ti.field(ti.i32, ns)
        self.n_shapes = ti.field(ti.i32, ())
        self._local_sphere = np.zeros((ns, 4), np.float32)

        self.n = ti.field(ti.i32, ())
        self.n_bodies = ti.field(ti.i32, ())
        self.n_boxes = ti.field(ti.i32, ())
        self.dt = ti.field(ti.f32, ())
        self._R_np = np.zeros((ns, 3, 3), np.float32)  # host copies of the current poses
        self._t_np = np.zeros((ns, 3), np.float32)

    # --- kernels evaluated on the host, for constants -----------------------------
    def _poly6_np(self, r2: float) -> float:
        h2 = self.h * self.h
        return self.poly6_c * (h2 - r2) ** 3 if r2 < h2 else 0.0

    def _akinci_np(self, r: float) -> float:
        h = self.h
        if r <= 0 or r >= h:
            return 0.0
        base = 32.0 / (math.pi * h**9)
        if 2 * r > h:
            return base * (h - r) ** 3 * r**3
        return base * (2 * (h - r) ** 3 * r**3 - h**6 / 64.0)

    def _lattice_offsets(self) -> np.ndarray:
        k = int(math.ceil(self.h / self.settings.spacing))
        g = np.arange(-k, k + 1) * self.settings.spacing
        pts = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
        return pts[np.einsum("ij,ij->i", pts, pts) < self.h**2]

    def _wall_tables(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """psi(d) = sum of W over the lattice beyond a plane at distance d, and psi'(d).

        Sampled at d = k h / n, k = 0..n; the virtual lattice's first layer lies half a
        spacing beyond the surface, as a fluid layer's would."""
        sp = self.settings.spacing
        k = int(math.ceil(self.h / sp)) + 1
        g = np.arange(-k, k + 1) * sp
        xy = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
        r2_xy = np.einsum("ij,ij->i", xy, xy)
        psi = np.zeros(n + 1)
        dpsi = np.zeros(n + 1)
        for m in range(n + 1):
            d = m * self.h / n
            for layer in range(k + 1):
                z = d + 0.5 * sp + layer * sp
                if z >= self.h:
                    break
                r2 = r2_xy + z * z
                inside = r2 < self.h**2
                psi[m] += float(np.sum(self.poly6_c * (self.h**2 - r2[inside]) ** 3))
                # d/dd W(sqrt(r_xy^2 + z^2)) = W'(r) z / r, with poly6' = -6 c r (h^2-r^2)^2
                dpsi[m] += float(np.sum(-6.0 * self.poly6_c * (self.h**2 - r2[inside]) ** 2 * z))
        return psi, dpsi

    def _lattice_density(self) -> float:
        """Rest density: the kernel sum of a particle inside a cubic lattice at rest spacing."""
        r2 = np.einsum("ij,ij->i", *(2 * [self._lattice_offsets()]))
        return float(sum(self._poly6_np(float(v)) for v in r2))

    def _lattice_stiffness(self) -> float:
        """sum_k |grad_k C|^2 for a particle in the rest lattice (the PBF eq. 9 denominator)."""
        offs = self._lattice_offsets()
        total = np.zeros(3)
        sq = 0.0
        for o in offs:
            r = float(np.linalg.norm(o))
            if r <= 1e-9 or r >= self.h:
                continue
            g = self.spiky_c * (self.h - r) ** 2 * o / r / self.rho0
            total += g
            sq += float(g @ g)
        return sq + float(total @ total)

    # --- host API ------------------------------------------------------------------
    def reset(
        self,
        positions: np.ndarray,
        material: np.ndarray,
        body: np.ndarray,
        inv_mass: np.ndarray,
        boxes: np.ndarray,
        shape_R: np.ndarray,
        shape_t: np.ndarray,
    ) -> None:
        """Load a scene. ``positions`` (N, 3); ``body`` (N,) is -1 or a body index whose
        particles are contiguous; ``boxes`` (B, 7) rows of [shape, centre xyz, half xyz]
        in the shape's frame; ``shape_R`` (S, 3, 3), ``shape_t`` (S, 3) the initial poses."""
        n = len(positions)
        if n > self.max_particles:
            raise ValueError(f"positions: {n} particles exceed the allocated {self.max_particles}")
        pad = self.max_particles - n
        pos = np.concatenate([positions, np.zeros((pad, 3))]).astype(np.float32)
        self.x.from_numpy(pos)
        self.p.from_numpy(pos)
        self.v.from_numpy(np.zeros_like(pos))
        self.material.from_numpy(np.concatenate([material, np.zeros(pad)]).astype(np.int32))
        self.body.from_numpy(np.concatenate([body, -np.ones(pad)]).astype(np.int32))
        self.inv_mass.from_numpy(np.concatenate([inv_mass, np.ones(pad)]).astype(np.float32))
        q = np.zeros((self.max_particles, 3), np.float32)
        n_bodies = int(body.max()) + 1 if (body >= 0).any() else 0
        starts = np.zeros(self.body_start.shape[0], np.int32)
        sizes = np.zeros_like(starts)
        for b in range(n_bodies):
            idx = np.flatnonzero(body == b)
            if len(idx) == 0 or idx[-1] - idx[0] + 1 != len(idx):
                raise ValueError(f"body {b}: particles must be contiguous")
            starts[b], sizes[b] = idx[0], len(idx)
            q[idx] = positions[idx] - positions[idx].mean(0)
        self.q.from_numpy(q)
        self.body_start.from_numpy(starts)
        self.body_size.from_numpy(sizes)
        self.n[None] = n
        self.n_bodies[None] = n_bodies

        nb = self.box_center.shape[0]
        if len(boxes) > nb:
            raise ValueError(f"boxes: {len(boxes)} exceed the allocated {nb}")
        bx = np.zeros((nb, 7), np.float32)
        bx[: len(boxes)] = boxes
        self.box_center.from_numpy(bx[:, 1:4])
        self.box_half.from_numpy(bx[:, 4:7])
        self.n_boxes[None] = len(boxes)
        self._local_sphere[:] = 0.0
        starts = np.zeros(self.shape_box_start.shape[0], np.int32)
        counts = np.zeros_like(starts)
        shape_of = bx[: len(boxes), 0].astype(int)
        if len(shape_of) and np.any(np.diff(shape_of) < 0):
            raise ValueError("boxes: rows must be grouped by shape, in increasing shape order")
        for sh in range(len(shape_t)):
            rows = bx[: len(boxes)][shape_of == sh]
            idx = np.flatnonzero(shape_of == sh)
            if len(idx):
                starts[sh], counts[sh] = idx[0], len(idx)
            if len(rows):
                lo = (rows[:, 1:4] - rows[:, 4:7]).min(0)
                hi = (rows[:, 1:4] + rows[:, 4:7]).max(0)
                self._local_sphere[sh, :3] = 0.5 * (lo + hi)
                self._local_sphere[sh, 3] = 0.5 * float(np.linalg.norm(hi - lo))
        self.shape_radius.from_numpy(self._local_sphere[:, 3].copy())
        self.shape_box_start.from_numpy(starts)
        self.shape_box_count.from_numpy(counts)
        self.n_shapes[None] = len(shape_t)
        self._R_np[:] = np.eye(3, dtype=np.float32)
        self._t_np[:] = 0.0
        self.set_shape_poses(shape_R, shape_t)
        self.set_shape_poses(shape_R, shape_t)  # prev == current: shapes at rest
        self.overflow[None] = 0

    def set_shape_poses(self, R: np.ndarray, t: np.ndarray) -> None:
        """Move the kinematic shapes to their pose at the end of the next substep."""
        self._R_np[: len(R)] = R
        self._t_np[: len(t)] = t
        centres = np.einsum("sij,sj->si", self._R_np, self._local_sphere[:, :3]) + self._t_np
        # One array, one launch: this runs every substep.
        packed = np.concatenate([self._R_np.reshape(-1, 9), self._t_np, centres], axis=1).astype(np.float32)
        self._upload_poses(packed)

    @ti.kernel
    def _upload_poses(self, packed: ti.types.ndarray()):
        for sh in range(self.shape_R.shape[0]):
            self.shape_R_prev[sh] = self.shape_R[sh]
            self.shape_t_prev[sh] = self.shape_t[sh]
            for a, b in ti.static(ti.ndrange(3, 3)):
                self.shape_R[sh][a, b] = packed[sh, 3 * a + b]
            for a in ti.static(range(3)):
                self.shape_t[sh][a] = packed[sh, 9 + a]
                self.shape_centre[sh][a] = packed[sh, 12 + a]

    def step(self, dt: float) -> None:
        """One substep of length ``dt`` seconds (PBF Algorithm 1)."""
        self.dt[None] = dt
        self._predict()
        self._collide_all()
        self._build_neighbors()
        for _ in range(self.settings.iterations):
            self._compute_lambda()
            self._compute_dp()
            self._apply_dp()
            self._collide_all()
            # Last, so bodies leave every substep exactly rigid; what this pushes back
            # into a wall is far less than a particle radius and is undone next iteration.
            self._shape_match()
        self._finalize_velocity()
        self._viscosity_cohesion()
        self._commit()

    def positions(self) -> np.ndarray:
        return self.x.to_numpy()[: self.n[None]]

    # --- taichi functions ----------------------------------------------------------
    @ti.func
    def poly6(self, r2):
        h2 = self.h * self.h
        w = 0.0
        if r2 < h2:
            d = h2 - r2
            w = self.poly6_c * d * d * d
        return w

    @ti.func
    def spiky_grad(self, r, rn):
        g = ti.Vector([0.0, 0.0, 0.0])
        if 1e-9 < rn < self.h:
            d = self.h - rn
            g = self.spiky_c * d * d * r / rn
        return g

    @ti.func
    def akinci(self, rn):
        h = self.h
        c = 0.0
        if 0.0 < rn < h:
            base = 32.0 / (math.pi * h**9)
            d = h - rn
            if 2.0 * rn > h:
                c = base * d * d * d * rn * rn * rn
            else:
                c = base * (2.0 * d * d * d * rn * rn * rn - h**6 / 64.0)
        return c * self.coh_norm

    @ti.func
    def wall_lookup(self, d):
        """(psi, psi') at distance d from a half-space wall, linearly interpolated."""
        u = ti.min(ti.max(d, 0.0) / self.h * self.n_wall_table, self.n_wall_table - 1e-3)
        k = ti.cast(ti.floor(u), ti.i32)
        f = u - k
        psi = self.wall_psi[k] * (1 - f) + self.wall_psi[k + 1] * f
        dpsi = self.wall_dpsi[k] * (1 - f) + self.wall_dpsi[k + 1] * f
        return psi, dpsi

    @ti.func
    def wall_density(self, pi):
        """Density and its gradient at pi from the boxes and the table (slabs: the box's
        thinnest extent is the slab thickness)."""
        rho = 0.0
        grad = ti.Vector([0.0, 0.0, 0.0])
        for sh in range(self.n_shapes[None]):
            if (pi - self.shape_centre[sh]).norm() < self.shape_radius[sh] + self.h:
                rot = self.shape_R[sh]
                loc0 = rot.transpose() @ (pi - self.shape_t[sh])
                for b in range(self.shape_box_start[sh], self.shape_box_start[sh] + self.shape_box_count[sh]):
                    loc = loc0 - self.box_center[b]
                    half = self.box_half[b]
                    out = ti.max(ti.abs(loc) - half, 0.0)
                    d = out.norm()
                    if d < self.h:
                        thick = 2.0 * ti.min(half[0], ti.min(half[1], half[2]))
                        psi0, dpsi0 = self.wall_lookup(d)
                        psi1, dpsi1 = self.wall_lookup(d + thick)
                        nrm = ti.Vector([0.0, 0.0, 1.0])
                        if d > 1e-9:
                            nrm = rot @ (out * ti.math.sign(loc) / d)
                        rho += psi0 - psi1
                        grad += (dpsi0 - dpsi1) * nrm
        if pi[2] < self.h:
            psi, dpsi = self.wall_lookup(pi[2])
            rho += psi
            grad += dpsi * ti.Vector([0.0, 0.0, 1.0])
        return rho, grad

    @ti.func
    def cell_of(self, pos):
        c = ti.cast(ti.floor((pos - ti.Vector(self.domain_lo)) / self.cell_size), ti.i32)
        return ti.max(ti.min(c, ti.Vector(self.grid_dims) - 1), 0)

    @ti.func
    def friction(self, rel, normal, pen, mu_s, mu_k):
        """Position-based friction (Macklin 2014, eq. 24): the tangential displacement to
        remove, all of it below the static cone, a kinetic fraction above it."""
        t = rel - rel.dot(normal) * normal
        tn = t.norm()
        out = ti.Vector([0.0, 0.0, 0.0])
        if tn > 1e-12:
            if tn < mu_s * pen:
                out = t
            else:
                out = t * ti.min(mu_k * pen / tn, 1.0)
        return out

    # --- kernels -------------------------------------------------------------------
    @ti.kernel
    def _predict(self):
        dt = self.dt[None]
        g = ti.Vector([0.0, 0.0, -self.settings.gravity])
        keep = ti.max(1.0 - self.settings.damping * dt, 0.0)
        vmax = self.settings.max_speed
        for i in range(self.n[None]):
            v = (self.v[i] + g * dt) * keep
            vn = v.norm()
            if vn > vmax:
                v *= vmax / vn
            self.v[i] = v
            self.p[i] = self.x[i] + v * dt

    @ti.func
    def linear_cell(self, c):
        return (c[0] * self.grid_dims[1] + c[1]) * self.grid_dims[2] + c[2]

    @ti.func
    def start_of(self, c):
        return self.cell_start[ti.min(ti.max(c, self.cell_range[0]), self.cell_range[1] + 1)]

    @ti.kernel
    def _build_neighbors(self):
        # Serial counting sort: every cell's particles stay in index order, so the
        # neighbour lists, and with them every floating-point sum, do not depend on threads.
        for i in range(self.n[None]):
            self.particle_cell[i] = self.linear_cell(self.cell_of(self.p[i]))
        ti.loop_config(serialize=True)
        for i in range(self.n[None]):
            c = self.particle_cell[i]
            self.cell_count[c] += 1
            if i == 0:
                self.cell_range[0] = c
                self.cell_range[1] = c
            self.cell_range[0] = ti.min(self.cell_range[0], c)
            self.cell_range[1] = ti.max(self.cell_range[1], c)
        # Offsets only over the occupied range; lookups outside it clamp to its ends
        # (start_of), where the offsets are 0 and n.
        self.cell_start[self.cell_range[0]] = 0
        ti.loop_config(serialize=True)
        for c in range(self.cell_range[0], self.cell_range[1] + 1):
            self.cell_start[c + 1] = self.cell_start[c] + self.cell_count[c]
        ti.loop_config(serialize=True)
        for k in range(self.n[None]):
            i = self.n[None] - 1 - k  # each cell fills from its end, so backwards keeps index order
            c = self.particle_cell[i]
            self.cell_count[c] -= 1  # and the counts return to zero for the next substep
            self.sorted_ids[self.cell_start[c] + self.cell_count[c]] = i
        for k in range(self.n[None]):
            self.sorted_p[k] = self.p[self.sorted_ids[k]]
        s2 = self.search * self.search
        nz = self.grid_dims[2]
        for m in range(self.n[None]):
            i = self.sorted_ids[m]  # in cell order, so consecutive queries share cells in cache
            pi = self.sorted_p[m]
            ci = self.cell_of(pi)
            z0 = ti.max(ci[2] - 1, 0)
            z1 = ti.min(ci[2] + 1, nz - 1)
            cnt = 0
            for off in ti.static(ti.grouped(ti.ndrange((-1, 2), (-1, 2)))):
                x = ci[0] + off[0]
                y = ci[1] + off[1]
                if 0 <= x < self.grid_dims[0] and 0 <= y < self.grid_dims[1]:
                    col = (x * self.grid_dims[1] + y) * nz
                    for k in range(self.start_of(col + z0), self.start_of(col + z1 + 1)):
                        r = pi - self.sorted_p[k]
                        if r.dot(r) < s2:
                            j = self.sorted_ids[k]
                            if j != i:
                                if cnt < self.max_neighbors:
                                    self.nbr[i, cnt] = j
                                    cnt += 1
                                else:
                                    self.overflow[None] += 1
            self.nbr_count[i] = cnt

    @ti.kernel
    def _compute_lambda(self):
        """PBF eq. 1-11, with solids weighted into the density (unified sec. 7.1)."""
        sd = self.settings.solid_density_scale
        eps = self.settings.lambda_relaxation * self.rest_stiffness
        for i in range(self.n[None]):
            if self.material[i] == FLUID:
                pi = self.p[i]
                rho_w, grad_w = self.wall_density(pi)
                rho = self.poly6(0.0) + rho_w
                self.grad_wall[i] = grad_w / self.rho0
                # Sums of unscaled kernel gradients; 1 / rho0 is applied once at the end.
                grad_sum = ti.Vector([0.0, 0.0, 0.0])
                sq_sum = 0.0
                for k in range(self.nbr_count[i]):
                    j = self.nbr[i, k]
                    r = pi - self.p[j]
                    r2 = r.dot(r)
                    wj = 1.0
                    if self.material[j] != FLUID:
                        wj = sd
                    rho += wj * self.poly6(r2)
                    g = wj * self.spiky_grad(r, ti.sqrt(r2))
                    grad_sum += g
                    sq_sum += self.inv_mass[j] * g.dot(g)
                grad_i = self.grad_wall[i] + grad_sum / self.rho0
                sum_sq = sq_sum / (self.rho0 * self.rho0) + self.inv_mass[i] * grad_i.dot(grad_i)
                # Unilateral: a deficient neighbourhood (free surface) is not pulled in,
                # which would be the tensile instability; cohesion is a separate term.
                c = ti.max(rho / self.rho0 - 1.0, 0.0)
                self.lam[i] = -c / (sum_sq + eps)
            else:
                self.lam[i] = 0.0

    @ti.kernel
    def _compute_dp(self):
        sd = self.settings.solid_density_scale
        scorr_k = self.settings.scorr_k / self.rest_stiffness
        inv_rho0 = 1.0 / self.rho0
        inv_w_dq = 1.0 / self.poly6_dq
        d0 = self.contact
        for i in range(self.n[None]):
            pi = self.p[i]
            mi = self.material[i]
            wi = self.inv_mass[i]
            dens = ti.Vector([0.0, 0.0, 0.0])
            contact = ti.Vector([0.0, 0.0, 0.0])
            n_contacts = 0
            lam_i = self.lam[i]
            fluid_sum = ti.Vector([0.0, 0.0, 0.0])  # fluid pairs, scaled by 1 / rho0 at the end
            if mi == FLUID:  # the walls' share of grad_i C_i; walls do not move
                dens += lam_i * self.grad_wall[i]
            for k in range(self.nbr_count[i]):
                j = self.nbr[i, k]
                mj = self.material[j]
                r = pi - self.p[j]
                r2 = r.dot(r)
                rn = ti.sqrt(r2)
                if mi == FLUID and mj == FLUID:
                    ratio = self.poly6(r2) * inv_w_dq
                    scorr = -scorr_k * ratio**self.settings.scorr_n
                    fluid_sum += (lam_i + self.lam[j] + scorr) * self.spiky_grad(r, rn)
                else:
                    if mi == FLUID:  # C_i's gradient with respect to p_i, solid neighbour j
                        dens += wi * sd * self.lam[i] * self.spiky_grad(r, rn) * inv_rho0
                    elif mj == FLUID:  # reaction on solid i from fluid constraint C_j
                        dens += wi * sd * self.lam[j] * self.spiky_grad(r, rn) * inv_rho0
                    same_body = mi == RIGID and mj == RIGID and self.body[i] == self.body[j]
                    if not same_body and 1e-9 < rn < d0:
                        wj = self.inv_mass[j]
                        share = wi / (wi + wj)
                        nrm = r / rn
                        pen = d0 - rn
                        corr = share * pen * nrm
                        if mi != FLUID and mj != FLUID:
                            rel = (pi - self.x[i]) - (self.p[j] - self.x[j])
                            corr -= share * self.friction(
                                rel, nrm, pen, self.settings.friction_static, self.settings.friction_kinetic
                            )
                        contact += corr
                        n_contacts += 1
            if n_contacts > 0:
                contact *= self.settings.sor / n_contacts
            self.dp[i] = dens + fluid_sum * inv_rho0 + contact

    @ti.kernel
    def _apply_dp(self):
        for i in range(self.n[None]):
            self.p[i] += self.dp[i]

    @ti.kernel
    def _shape_match(self):
        # Shape matching (Mueller 2005): project each body onto its best rigid motion.
        # Bodies run in parallel; their sums run serially, in index order.
        for b in range(self.n_bodies[None]):
            start = self.body_start[b]
            size = self.body_size[b]
            c = ti.Vector([0.0, 0.0, 0.0])
            for k in range(size):
                c += self.p[start + k]
            c /= size
            a = ti.Matrix.zero(ti.f32, 3, 3)
            for k in range(size):
                a += (self.p[start + k] - c).outer_product(self.q[start + k])
            rot, _ = ti.polar_decompose(a)
            for k in range(size):
                self.p[start + k] = c + rot @ self.q[start + k]

    @ti.kernel
    def _collide_all(self):
        r = self.radius
        lo = ti.Vector(self.domain_lo) + r
        hi = ti.Vector(self.domain_hi) - r
        for i in range(self.n[None]):
            pi = self.p[i]
            xi = self.x[i]
            mu_s = 0.0
            mu_k = 0.0
            if self.material[i] != FLUID:
                mu_s = self.settings.shape_friction_static
                mu_k = self.settings.shape_friction_kinetic
            for sh in range(self.n_shapes[None]):
                # The previous pose's sphere is within max_speed * dt of this one.
                if (pi - self.shape_centre[sh]).norm() > self.shape_radius[sh] + 2.0 * r:
                    continue
                rot = self.shape_R[sh]
                tr = self.shape_t[sh]
                for b in range(self.shape_box_start[sh], self.shape_box_start[sh] + self.shape_box_count[sh]):
                    c = self.box_center[b]
                    hb = self.box_half[b] + r
                    loc = rot.transpose() @ (pi - tr) - c
                    if abs(loc[0]) < hb[0] and abs(loc[1]) < hb[1] and abs(loc[2]) < hb[2]:
                        # Leave through the face the particle came from, judged in the box's
                        # previous pose: a thin wall can then never be crossed.
                        prev = self.shape_R_prev[sh].transpose() @ (xi - self.shape_t_prev[sh]) - c
                        axis = 0
                        best = -1e9
                        for a in ti.static(range(3)):
                            out = abs(prev[a]) - hb[a]
                            if out > best:
                                best = out
                                axis = a
                        side = 1.0
                        if best > -1e-6:
                            for a in ti.static(range(3)):
                                if a == axis and prev[a] < 0:
                                    side = -1.0
                        else:  # it was already inside: shortest way out
                            least = 1e9
                            for a in ti.static(range(3)):
                                pen_a = hb[a] - abs(loc[a])
                                if pen_a < least:
                                    least = pen_a
                                    axis = a
                            for a in ti.static(range(3)):
                                if a == axis and loc[a] < 0:
                                    side = -1.0
                        e = ti.Vector([0.0, 0.0, 0.0])
                        for a in ti.static(range(3)):
                            if a == axis:
                                loc[a] = side * hb[a]
                                e[a] = side
                        new = tr + rot @ (c + loc)
                        if new[2] < 0.5 * r:
                            # That face would put it under the table (a board lowered onto a
                            # grain): squeeze it out through the nearest face that does not.
                            # Half a radius of slack: a grain resting on the table sits at
                            # z = r up to float32 round-off, and the table handles the rest.
                            loc0 = rot.transpose() @ (pi - tr) - c
                            least = 1e9
                            for a in ti.static(range(3)):
                                for sgn in ti.static((-1.0, 1.0)):
                                    cand = loc0
                                    cand[a] = sgn * hb[a]
                                    w = tr + rot @ (c + cand)
                                    d = (cand - loc0).norm()
                                    if w[2] >= 0.5 * r and d < least:
                                        least = d
                                        loc = cand
                                        e = ti.Vector([0.0, 0.0, 0.0])
                                        e[a] = sgn
                            new = tr + rot @ (c + loc)
                        pen = (new - pi).norm()
                        normal = rot @ e
                        moved = new - (self.shape_t_prev[sh] + self.shape_R_prev[sh] @ (c + loc))
                        rel = (new - xi) - moved
                        new -= self.friction(rel, normal, pen, mu_s, mu_k)
                        pi = new
            if pi[2] < r:  # the table, z = 0
                pen = r - pi[2]
                pi[2] = r
                pi -= self.friction(pi - xi, ti.Vector([0.0, 0.0, 1.0]), pen, mu_s, mu_k)
            pi = ti.max(ti.min(pi, hi), lo)
            self.p[i] = pi

    @ti.kernel
    def _finalize_velocity(self):
        inv_dt = 1.0 / self.dt[None]
        for i in range(self.n[None]):
            self.v[i] = (self.p[i] - self.x[i]) * inv_dt

    @ti.kernel
    def _viscosity_cohesion(self):
        """XSPH viscosity (PBF eq. 17) and cohesion, among fluid particles only."""
        c_visc = self.settings.xsph_viscosity / self.rho0
        coh = self.settings.cohesion * self.settings.gravity * self.dt[None]
        for i in range(self.n[None]):
            dv = ti.Vector([0.0, 0.0, 0.0])
            if self.material[i] == FLUID:
                pi = self.p[i]
                for k in range(self.nbr_count[i]):
                    j = self.nbr[i, k]
                    if self.material[j] == FLUID:
                        r = pi - self.p[j]
                        rn = r.norm()
                        if 1e-9 < rn < self.h:
                            dv += c_visc * (self.v[j] - self.v[i]) * self.poly6(rn * rn)
                            dv -= coh * self.akinci(rn) * r / rn
            self.dv[i] = dv

    @ti.kernel
    def _commit(self):
        for i in range(self.n[None]):
            self.v[i] += self.dv[i]
            self.x[i] = self.p[i]
