"""Offscreen multi-view rendering of simulated frames with pyrender.

One ``FrameRenderer`` holds one GL context (EGL; Mesa's llvmpipe on a CPU) and renders
every view of a frame twice: shaded colour for ``rgb`` and flat labels for the true
``segmentation``. Shapes may be glass (``shape_opacity`` < 1): blended over what lies
behind them, as FleX draws its cups, so the water inside a cup is seen. The shapes and
the table are built once per trajectory and only moved per frame; the water surface and
the granular instances are rebuilt per frame. With ``supersampling`` s > 1 (odd) the
context draws at s times the resolution: a colour pixel is the mean of its s x s block
(anti-aliasing, as FleX's 8x multisampling), while the segmentation and the depth keep
the block's centre sample, which lies at the pixel's centre, where a ray samples it.
"""

from __future__ import annotations

import os

import numpy as np
import trimesh

from intphys import labels as L
from intphys.config import AppearanceParams
from intphys.io.sim import MATERIAL_FLUID, MATERIAL_GRANULAR
from intphys.render.geometry import cube_poses, cube_template, fluid_surface

Z_NEAR, Z_FAR = 0.05, 100.0
TABLE_THICKNESS = 0.1
TABLE_DROP = 2e-3


def _pyrender():
    """Import pyrender headless. EGL unless the caller chose a platform; with
    multisampling off, each pixel shows the surface at its centre, as a NeRF ray samples
    it, and the colour of an edge pixel is never a blend of two labels."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    import pyrender
    import pyrender.renderer as pr
    from OpenGL import GL

    if not getattr(pr, "_intphys_no_msaa", False):
        enable = pr.glEnable

        def gl_enable(cap: int) -> None:
            if cap != GL.GL_MULTISAMPLE:
                enable(cap)

        pr.glEnable = gl_enable
        pr._intphys_no_msaa = True
    return pyrender


def _material(pyrender, rgb: tuple[int, int, int], alpha: float = 1.0):
    c = [v / 255.0 for v in rgb] + [alpha]
    mode = "BLEND" if alpha < 1.0 else "OPAQUE"
    return pyrender.MetallicRoughnessMaterial(
        baseColorFactor=c, metallicFactor=0.0, roughnessFactor=1.0, alphaMode=mode
    )


class FrameRenderer:
    """Renders frames of one trajectory from fixed cameras.

    ``world_to_camera`` (V, 4, 4) and ``intrinsics`` (V, 3, 3) in the contract's
    convention; ``traj`` is a sim-store record (``intphys.io.sim.read_trajectory``)."""

    def __init__(
        self,
        width: int,
        height: int,
        world_to_camera: np.ndarray,
        intrinsics: np.ndarray,
        look: AppearanceParams,
        table_size_xy: tuple[float, float],
        shape_opacity: float = 1.0,
        supersampling: int = 1,
    ) -> None:
        if supersampling < 1 or supersampling % 2 == 0:
            raise ValueError(f"supersampling: expected an odd integer >= 1, got {supersampling}")
        self.pyrender = _pyrender()
        self.width, self.height, self.look = width, height, look
        self.shape_opacity = float(shape_opacity)
        self.world_to_camera, self.K = np.asarray(world_to_camera), np.asarray(intrinsics)
        self.ss = s = int(supersampling)
        # the drawn image's intrinsics: pixel coordinates scale by s, so an output pixel's
        # centre c + 0.5 is the centre sample's, s * c + s // 2 + 0.5
        self.K_drawn = self.K.copy()
        self.K_drawn[:, :2, :] *= s
        self.table_size_xy = table_size_xy
        self.gl = self.pyrender.OffscreenRenderer(width * s, height * s)
        # GL starts with multisampling on, and pyrender only turns it off for a SEG pass.
        from OpenGL import GL

        self.gl._platform.make_current()
        GL.glDisable(GL.GL_MULTISAMPLE)
        self._sphere = trimesh.creation.icosphere(subdivisions=look.sphere_subdivisions, radius=1.0)
        self._box = trimesh.creation.box(extents=(2.0, 2.0, 2.0))

    def close(self) -> None:
        self.gl.delete()

    # --- per-trajectory scene -------------------------------------------------------
    def begin(self, traj: dict) -> None:
        """Build the static part of the scene for one trajectory."""
        pr, look = self.pyrender, self.look
        self.traj = traj
        attrs = traj["attrs"]
        self.spacing = float(attrs["particle_spacing"])
        self.material = np.asarray(traj["particles/material"])
        self.instance = np.asarray(traj["particles/instance"])
        bg = [v / 255.0 for v in look.background_rgb] + [1.0]
        self.scene = scene = pr.Scene(bg_color=bg, ambient_light=[look.ambient] * 3)
        self.labels: dict = {}

        table = self._box_mesh((0.5 * self.table_size_xy[0], 0.5 * self.table_size_xy[1], 0.5 * TABLE_THICKNESS))
        pose = np.eye(4)
        # A hair below z = 0: boxes standing on the table would otherwise share its plane,
        # and which of two coincident faces wins depends on pyrender's (unordered) draw order.
        pose[2, 3] = -0.5 * TABLE_THICKNESS - TABLE_DROP
        node = scene.add(pr.Mesh.from_trimesh(table, material=_material(pr, look.table_rgb)), pose=pose)
        self.labels[node] = L.BACKGROUND

        # shapes: one mesh per shape (its boxes merged: fewer draws), posed each frame
        self.shape_nodes = []
        boxes = np.asarray(traj["shapes/boxes"], np.float64)
        shape_mat = _material(pr, look.shape_rgb, self.shape_opacity)
        for shape in np.unique(boxes[:, 0]).astype(int):
            parts = []
            for row in boxes[boxes[:, 0] == shape]:
                part = self._box_mesh(row[4:7])
                part.apply_translation(row[1:4])
                parts.append(part)
            node = scene.add(pr.Mesh.from_trimesh(trimesh.util.concatenate(parts), material=shape_mat))
            self.labels[node] = L.SHAPE
            self.shape_nodes.append((node, shape))
        # glass shapes hide nothing: the segmentation and depth_of_others look through them
        self.glass_nodes = {node for node, _ in self.shape_nodes} if self.shape_opacity < 1.0 else set()

        # cubes: one box each, posed by a rigid fit of its lattice
        self.cube_nodes = []
        n_cubes = int(self.instance.max()) + 1 if (self.instance >= 0).any() else 0
        if n_cubes:
            if n_cubes > len(look.cube_rgb):
                raise ValueError(f"render.appearance.cube_rgb: {len(look.cube_rgb)} colours for {n_cubes} cubes")
            per_cube = int((self.instance == 0).sum())
            self.cube_lattice, half = cube_template(per_cube, self.spacing)
            for k in range(n_cubes):
                box = self._box_mesh((half, half, half))
                mesh = pr.Mesh.from_trimesh(box, material=_material(pr, look.cube_rgb[k]))
                node = scene.add(mesh, pose=np.eye(4))
                self.labels[node] = L.cube_label(k)
                self.cube_nodes.append(node)

        # lights fixed in the world, so a surface looks the same from every camera
        key = pr.DirectionalLight(color=np.ones(3), intensity=look.key_light)
        fill = pr.DirectionalLight(color=np.ones(3), intensity=look.fill_light)
        scene.add(key, pose=_light_pose(direction=(0.35, 0.25, -1.0)))
        scene.add(fill, pose=_light_pose(direction=(-0.6, -0.5, -0.4)))
        cam = pr.IntrinsicsCamera(fx=1.0, fy=1.0, cx=0.0, cy=0.0, znear=Z_NEAR, zfar=Z_FAR)
        self.cam_node = scene.add(cam, pose=np.eye(4))
        self.dynamic_nodes: list = []

    def _box_mesh(self, half):
        m = self._box.copy()
        m.apply_transform(np.diag([half[0], half[1], half[2], 1.0]))
        return trimesh.Trimesh(m.vertices, m.faces, process=False)

    def _set_frame(self, f: int) -> None:
        pr, look, scene = self.pyrender, self.look, self.scene
        for node in self.dynamic_nodes:
            scene.remove_node(node)
            self.labels.pop(node, None)
        self.dynamic_nodes = []
        poses = np.asarray(self.traj["shapes/pose"][f], np.float64)
        for node, shape in self.shape_nodes:
            scene.set_pose(node, poses[shape])
        x = np.asarray(self.traj["particles/position"][f], np.float64)
        if self.cube_nodes:
            for node, pose in zip(self.cube_nodes, cube_poses(x, self.instance, self.cube_lattice), strict=True):
                scene.set_pose(node, pose)
        water = x[self.material == MATERIAL_FLUID]
        if len(water):
            fs = look.fluid_surface
            v, faces, normals = fluid_surface(water, self.spacing, fs.cell_spacings, fs.smoothing_spacings, fs.level)
            if len(faces):
                tm = trimesh.Trimesh(v, faces, vertex_normals=normals, process=False)
                self._add_dynamic(pr.Mesh.from_trimesh(tm, material=_material(pr, look.fluid_rgb)), L.FLUID)
        grains = x[self.material == MATERIAL_GRANULAR]
        if len(grains):
            r = look.granular_radius_spacings * self.spacing
            tf = np.tile(np.diag([r, r, r, 1.0]), (len(grains), 1, 1))
            tf[:, :3, 3] = grains
            mesh = pr.Mesh.from_trimesh(self._sphere, material=_material(pr, look.granular_rgb), poses=tf)
            self._add_dynamic(mesh, L.GRANULAR)

    def _add_dynamic(self, mesh, label: int) -> None:
        node = self.scene.add(mesh)
        self.labels[node] = label
        self.dynamic_nodes.append(node)

    # --- rendering ----------------------------------------------------------------
    def render(self, f: int, depth: bool = False) -> tuple[np.ndarray, np.ndarray] | tuple[np.ndarray, ...]:
        """Frame ``f`` from every camera: rgb (V, H, W, 3) uint8, segmentation (V, H, W)
        uint8 and, if asked, depth (V, H, W) float32 along the view (0 where empty; glass
        included). Under glass shapes the segmentation shows what is seen through them: an
        object behind the glass keeps its label, the shape's label covers the rest."""
        pr = self.pyrender
        self._set_frame(f)
        seg_map = {node: np.full(3, label, np.uint8) for node, label in self.labels.items()}
        v = len(self.world_to_camera)
        rgb = np.zeros((v, self.height, self.width, 3), np.uint8)
        seg = np.zeros((v, self.height, self.width), np.uint8)
        dep = np.zeros((v, self.height, self.width), np.float32)
        glass = self.glass_nodes
        if glass:  # objects first, glass shapes alone after: an object seen through glass is the object
            seg_map = {node: c for node, c in seg_map.items() if node not in glass}
            glass_map = {node: np.full(3, L.SHAPE, np.uint8) for node in glass}
        for i in range(v):
            self._aim(i)
            color, d = self.gl.render(self.scene, flags=pr.RenderFlags.NONE)
            labels, _ = self.gl.render(self.scene, flags=pr.RenderFlags.SEG, seg_node_map=seg_map)
            labels = labels[..., 0]
            if glass:
                over, _ = self.gl.render(self.scene, flags=pr.RenderFlags.SEG, seg_node_map=glass_map)
                labels = np.where((over[..., 0] == L.SHAPE) & ~_is_object(labels), L.SHAPE, labels)
            rgb[i], seg[i], dep[i] = self._resolve(color), self._centres(labels), self._centres(d)
        return (rgb, seg, dep) if depth else (rgb, seg)

    def _resolve(self, color: np.ndarray) -> np.ndarray:
        """(H s, W s, 3) drawn colour -> (H, W, 3): each s x s block's mean, rounded."""
        s = self.ss
        if s == 1:
            return color
        blocks = color.reshape(self.height, s, self.width, s, 3).astype(np.uint32).sum((1, 3))
        return ((blocks + s * s // 2) // (s * s)).astype(np.uint8)  # round half up, in integers: exact

    def _centres(self, image: np.ndarray) -> np.ndarray:
        """(H s, W s, ...) drawn labels or depth -> (H, W, ...): each block's centre sample."""
        s = self.ss
        return image if s == 1 else image[s // 2 :: s, s // 2 :: s]

    def depth_of_others(self, exclude: int) -> np.ndarray:
        """Depth (V, H, W) of the current frame with every object of label ``exclude``
        left out: what lies in front of that object's particles, for occlusion tests."""
        pr = self.pyrender
        keep = {
            node: np.zeros(3, np.uint8)
            for node, label in self.labels.items()
            if label != exclude and node not in self.glass_nodes
        }
        out = np.zeros((len(self.world_to_camera), self.height, self.width), np.float32)
        for i in range(len(out)):
            self._aim(i)
            _, d = self.gl.render(self.scene, flags=pr.RenderFlags.SEG, seg_node_map=keep)
            out[i] = self._centres(d)
        return out

    def _aim(self, i: int) -> None:
        K = self.K_drawn[i]
        cam = self.cam_node.camera
        cam.fx, cam.fy, cam.cx, cam.cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        self.scene.set_pose(self.cam_node, np.linalg.inv(self.world_to_camera[i]))


def _is_object(labels: np.ndarray) -> np.ndarray:
    """Pixels labelled fluid, granular or a cube (not background, the table or a shape)."""
    return (labels != L.BACKGROUND) & (labels != L.SHAPE)


def _light_pose(direction: tuple[float, float, float]) -> np.ndarray:
    """A pose whose -z axis points along ``direction`` (pyrender's directional lights)."""
    d = np.asarray(direction, float)
    back = -d / np.linalg.norm(d)
    right = np.cross((0.0, 1.0, 0.0), back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2] = right, up, back
    return pose
