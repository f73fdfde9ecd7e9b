"""Strict loading of ``params.yaml`` into frozen dataclasses, one per stage section.

Params are read as YAML 1.2 with ruamel, as DVC reads them (so ``1e-3`` is a number and
``no`` is a string). Every key is checked against the dataclasses below: an unknown key
is an error that names the dotted key and suggests the closest known one; a wrong type
or an impossible value is an error that names the key, what was expected and what was
found. All checks run before a stage does any work.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

from ruamel.yaml import YAML
from ruamel.yaml.error import YAMLError

SCENES = ("FluidPour", "FluidCubeShake", "GranularPush")
SETTINGS = ("Env1", "Env2", "Env3", "Env4", "Extrapolate")
SceneName = Literal["FluidPour", "FluidCubeShake", "GranularPush"]
SettingName = Literal["Env1", "Env2", "Env3", "Env4", "Extrapolate"]

# The paper's supplementary "Robot Action Space" table (centimetres, robot frame: y up).
PAPER_ACTION_RANGES_CM: dict[str, dict[str, tuple[float, float]]] = {
    "FluidPour": {"x": (-29.11, -12.66), "y": (42.00, 60.00), "z": (-7.78, 7.78)},
    "FluidCubeShake": {"x": (-3.25, 42.25), "y": (19.25, 19.25), "z": (-24.50, 24.00)},
}


class ConfigError(ValueError):
    """A params file that cannot be used; the message names the file and dotted key."""


# --- sections ------------------------------------------------------------------------
@dataclass(frozen=True)
class ScaleParams:
    """One named size of the whole pipeline."""

    settings: tuple[SettingName, ...]
    """Which of the scene table's settings are simulated."""
    trajectories_per_setting: int
    frames_per_trajectory: int
    frame_dt_s: float
    """Seconds between stored frames."""
    particle_count_scale: float
    """Particle counts are the table's times this; spacing grows so volumes stay."""

    def _validate(self, key: str) -> None:
        _positive(self.trajectories_per_setting, f"{key}.trajectories_per_setting")
        _positive(self.frames_per_trajectory, f"{key}.frames_per_trajectory")
        _positive(self.frame_dt_s, f"{key}.frame_dt_s")
        if not 0 < self.particle_count_scale <= 1:
            raise ConfigError(
                f"{key}.particle_count_scale: expected a number in (0, 1], got {self.particle_count_scale}"
            )
        if not self.settings:
            raise ConfigError(f"{key}.settings: expected at least one setting")
        if len(set(self.settings)) != len(self.settings):
            raise ConfigError(f"{key}.settings: a setting is listed twice: {list(self.settings)}")


@dataclass(frozen=True)
class UnitsParams:
    cm_per_unit: float
    """Centimetres per scene unit, used to map the paper's robot action table (cm)."""
    gravity_units_per_s2: float

    def _validate(self, key: str) -> None:
        _positive(self.cm_per_unit, f"{key}.cm_per_unit")
        _positive(self.gravity_units_per_s2, f"{key}.gravity_units_per_s2")


@dataclass(frozen=True)
class SplitParams:
    train_fraction: float
    """Of each Env1-Env4 setting's trajectories; the rest are test. Extrapolate is test only."""

    def _validate(self, key: str) -> None:
        if not 0 < self.train_fraction < 1:
            raise ConfigError(f"{key}.train_fraction: expected a number in (0, 1), got {self.train_fraction}")


@dataclass(frozen=True)
class FluidPourSetting:
    cup_size_xyz: tuple[float, float, float]
    """X2, Y2, Z2 of the table: the pouring cup's width, depth, height (outer)."""
    container_size_xyz: tuple[float, float, float]
    """X1, Y1, Z1: the receiving container (outer)."""
    water_particles: int
    """Amount of water: particles at particle_count_scale 1; the water starts in the cup."""


@dataclass(frozen=True)
class FluidCubeShakeSetting:
    container_size_xy: tuple[float, float]
    """X1, Y1 of the table: the shaken container's width and depth (outer)."""
    cubes: int
    water_particles: int


@dataclass(frozen=True)
class GranularPushSetting:
    granular_particles: int


@dataclass(frozen=True)
class FluidPourActions:
    cup_x_cm: tuple[float, float]
    """Robot-frame ranges of the cup's pouring lip, as the paper's action table (y is height)."""
    cup_y_cm: tuple[float, float]
    cup_z_cm: tuple[float, float]
    tilt_deg: tuple[float, float]
    """Range of the cup's tilt about the world y axis (0 upright)."""
    tilt_segment_s: tuple[float, float]
    """Duration range of one tilt forward or back."""


@dataclass(frozen=True)
class FluidCubeShakeActions:
    container_x_cm: tuple[float, float]
    container_y_cm: tuple[float, float]
    container_z_cm: tuple[float, float]
    segment_s: tuple[float, float]
    """Duration range of one smooth move between random waypoints."""
    max_step_cm: float
    """Largest distance between consecutive waypoints."""


@dataclass(frozen=True)
class GranularPushActions:
    push_region_xy: tuple[float, float, float, float]
    """xmin, xmax, ymin, ymax of push start and end points (must lie on the table)."""
    push_length: tuple[float, float]
    speed_units_per_s: float
    lift_height: float
    """Height above the pile top at which the pusher travels between pushes."""
    travel_s: float
    """Seconds to lift, travel to the next start and lower."""


@dataclass(frozen=True)
class FluidPourScene:
    particle_spacing: float
    """Rest distance of particles at particle_count_scale 1 (scene units)."""
    settle_s: float
    """Simulated seconds before the first stored frame, shapes at rest."""
    robot_origin_cm: tuple[float, float, float]
    """Robot-frame point (cm) that maps to the world origin (table centre)."""
    container_centre_xy: tuple[float, float]
    """Where the receiving container stands (its jet lands ahead of the cup's lip)."""
    domain_min: tuple[float, float, float]
    domain_max: tuple[float, float, float]
    table_size_xy: tuple[float, float]
    settings: dict[SettingName, FluidPourSetting]
    actions: FluidPourActions


@dataclass(frozen=True)
class FluidCubeShakeScene:
    particle_spacing: float
    settle_s: float
    """Simulated seconds before the first stored frame, shapes at rest."""
    robot_origin_cm: tuple[float, float, float]
    domain_min: tuple[float, float, float]
    domain_max: tuple[float, float, float]
    table_size_xy: tuple[float, float]
    container_height: float
    """Z1 of the shaken container; the paper's table does not give it."""
    cube_size: float
    cube_density_ratio: float
    """Cube density over water density (< 1: cubes float)."""
    settings: dict[SettingName, FluidCubeShakeSetting]
    actions: FluidCubeShakeActions


@dataclass(frozen=True)
class GranularPushScene:
    particle_spacing: float
    settle_s: float
    """Simulated seconds before the first stored frame, shapes at rest."""
    domain_min: tuple[float, float, float]
    domain_max: tuple[float, float, float]
    table_size_xy: tuple[float, float]
    pile_region_xy: tuple[float, float, float, float]
    """xmin, xmax, ymin, ymax of the pile's random initial centre."""
    pile_aspect: float
    """Height over width of the column that collapses into the initial pile."""
    pusher_size_xyz: tuple[float, float, float]
    """Width (across the push), thickness (along it), height of the board."""
    pusher_width_scale: float
    """Multiplies the pusher width (the paper's wider-pusher test uses 2 and 5)."""
    settings: dict[SettingName, GranularPushSetting]
    actions: GranularPushActions


@dataclass(frozen=True)
class ScenesParams:
    FluidPour: FluidPourScene
    FluidCubeShake: FluidCubeShakeScene
    GranularPush: GranularPushScene

    def get(self, name: str) -> FluidPourScene | FluidCubeShakeScene | GranularPushScene:
        if name not in SCENES:
            raise ConfigError(f"scene {name!r}: expected one of {', '.join(SCENES)}{_suggest(name, SCENES)}")
        return getattr(self, name)


@dataclass(frozen=True)
class SolverParams:
    iterations: int
    kernel_radius_spacings: float
    lambda_relaxation: float
    scorr_k: float
    scorr_dq: float
    scorr_n: int
    xsph_viscosity: float
    cohesion: float
    solid_density_scale: float
    contact_distance_spacings: float
    friction_static: float
    friction_kinetic: float
    shape_friction_static: float
    shape_friction_kinetic: float
    sor: float
    cfl: float
    """Substep length = cfl * spacing / max_speed."""
    max_speed_units_per_s: float
    damping_per_s: float

    def _validate(self, key: str) -> None:
        _positive(self.iterations, f"{key}.iterations")
        for name in ("kernel_radius_spacings", "contact_distance_spacings", "cfl", "max_speed_units_per_s", "sor"):
            _positive(getattr(self, name), f"{key}.{name}")
        for name in (
            "lambda_relaxation",
            "scorr_k",
            "xsph_viscosity",
            "cohesion",
            "friction_static",
            "friction_kinetic",
            "shape_friction_static",
            "shape_friction_kinetic",
            "damping_per_s",
        ):
            if getattr(self, name) < 0:
                raise ConfigError(f"{key}.{name}: expected a number >= 0, got {getattr(self, name)}")
        if self.cfl > 1:
            raise ConfigError(f"{key}.cfl: expected a number in (0, 1], got {self.cfl}")


@dataclass(frozen=True)
class SimulateParams:
    arch: Literal["cpu", "gpu"]
    workers: int
    """Worker processes, one trajectory each at a time."""
    threads_per_worker: int
    wall_thickness: float
    shape_point_spacing: float
    """Spacing of the points sampled on shape surfaces (scene units)."""
    table_point_spacing: float
    """Spacing of the points sampled on the table top (scene units)."""
    solver: SolverParams

    def _validate(self, key: str) -> None:
        _positive(self.workers, f"{key}.workers")
        _positive(self.threads_per_worker, f"{key}.threads_per_worker")
        _positive(self.wall_thickness, f"{key}.wall_thickness")
        _positive(self.shape_point_spacing, f"{key}.shape_point_spacing")
        _positive(self.table_point_spacing, f"{key}.table_point_spacing")


@dataclass(frozen=True)
class CameraRigParams:
    """Cameras evenly around the z axis through ``target``, looking at it."""

    target: tuple[float, float, float]
    radius: float
    """Horizontal distance from the target."""
    heights: tuple[float, ...]
    """Camera heights above the table, cycled over the views (mixed elevations see
    into containers and around occluders)."""
    azimuth_offset_deg: float
    """Azimuth of the first camera, from +x towards +y."""
    fov_y_deg: float

    def _validate(self, key: str) -> None:
        _positive(self.radius, f"{key}.radius")
        if not self.heights:
            raise ConfigError(f"{key}.heights: expected at least one height")
        for i, h in enumerate(self.heights):
            if h <= self.target[2] - self.radius:
                raise ConfigError(f"{key}.heights[{i}]: {h} looks at the target from below the table")
        if not 0 < self.fov_y_deg < 180:
            raise ConfigError(f"{key}.fov_y_deg: expected a number in (0, 180), got {self.fov_y_deg}")


@dataclass(frozen=True)
class FluidSurfaceParams:
    """Water is drawn as the iso-surface of a smoothed particle density (marching cubes)."""

    cell_spacings: float
    """Grid cell, in particle spacings."""
    smoothing_spacings: float
    """Gaussian sigma, in particle spacings."""
    level: float
    """Iso-level, as a fraction of rest density. A lone particle's blob has radius
    sigma * sqrt(2 ln(peak / level)), peak = (2 pi)^-1.5 / sigma^3 (sigma in spacings):
    0.62 spacings, the radius of a drop of one particle's volume, at sigma 0.4, level 0.3."""

    def _validate(self, key: str) -> None:
        _positive(self.cell_spacings, f"{key}.cell_spacings")
        _positive(self.smoothing_spacings, f"{key}.smoothing_spacings")
        if not 0 < self.level < 1:
            raise ConfigError(f"{key}.level: expected a number in (0, 1), got {self.level}")


RGB = tuple[int, int, int]


@dataclass(frozen=True)
class AppearanceParams:
    """sRGB colours (0-255) chosen apart in hue, so the colour prior can tell them apart."""

    background_rgb: RGB
    table_rgb: RGB
    fluid_rgb: RGB
    granular_rgb: RGB
    shape_rgb: RGB
    """Cups, containers and the pusher."""
    cube_rgb: tuple[RGB, ...]
    """Cube k's colour; FluidCubeShake's Extrapolate has one more cube than any training
    setting, so its last colour is never seen in training (as in the paper)."""
    ambient: float
    key_light: float
    """Intensity of the light from above."""
    fill_light: float
    fluid_surface: FluidSurfaceParams
    granular_radius_spacings: float
    """Radius of a drawn grain, in particle spacings."""
    sphere_subdivisions: int
    """Icosphere subdivisions of a grain (0: 20 triangles; each step x4)."""
    shape_opacity: dict[SceneName, float]
    """Alpha of the shapes' colour per scene, in (0, 1]: below 1 they are glass, drawn
    over what lies behind them, so water inside a cup is seen (as in FleX's renders)."""
    supersampling: dict[SceneName, int]
    """Per scene, an odd s: each colour pixel is the mean of s x s samples (anti-aliasing;
    FleX's renderer, the paper's, draws with 8x multisampling); the segmentation and
    depth keep the sample at each pixel's centre. 1: one sample per pixel, at its centre."""

    def _validate(self, key: str) -> None:
        named = ("background_rgb", "table_rgb", "fluid_rgb", "granular_rgb", "shape_rgb")
        colours = {n: getattr(self, n) for n in named}
        colours.update({f"cube_rgb[{i}]": c for i, c in enumerate(self.cube_rgb)})
        for name, c in colours.items():
            if any(not 0 <= v <= 255 for v in c):
                raise ConfigError(f"{key}.{name}: expected three integers in [0, 255], got {list(c)}")
        for name in ("ambient", "key_light", "fill_light"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{key}.{name}: expected a number >= 0, got {getattr(self, name)}")
        _positive(self.granular_radius_spacings, f"{key}.granular_radius_spacings")
        if not 0 <= self.sphere_subdivisions <= 3:
            got = self.sphere_subdivisions
            raise ConfigError(f"{key}.sphere_subdivisions: expected an integer in [0, 3], got {got}")
        _require(self.shape_opacity, SCENES, f"{key}.shape_opacity")
        for scene, alpha in self.shape_opacity.items():
            if not 0 < alpha <= 1:
                raise ConfigError(f"{key}.shape_opacity.{scene}: expected a number in (0, 1], got {alpha}")
        _require(self.supersampling, SCENES, f"{key}.supersampling")
        for scene, s in self.supersampling.items():
            if s not in (1, 3, 5, 7):
                raise ConfigError(f"{key}.supersampling.{scene}: expected an odd integer in [1, 7], got {s}")


@dataclass(frozen=True)
class HsvRange:
    """OpenCV HSV bounds, inclusive: hue in [0, 179], saturation and value in [0, 255]."""

    hue: tuple[int, int]
    """A lower bound above the upper one wraps through 0 (reds)."""
    saturation: tuple[int, int]
    value: tuple[int, int]

    def _validate(self, key: str) -> None:
        if any(not 0 <= h <= 179 for h in self.hue):
            raise ConfigError(f"{key}.hue: expected two integers in [0, 179], got {list(self.hue)}")
        for name in ("saturation", "value"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi <= 255:
                raise ConfigError(f"{key}.{name}: expected [min, max] with 0 <= min <= max <= 255, got {[lo, hi]}")


@dataclass(frozen=True)
class ColourPriorParams:
    """The colour prior: a pixel takes the label of the range that holds it (fluid,
    granular, shapes, cube k); one that no range holds is background."""

    fluid: HsvRange
    granular: HsvRange
    shapes: HsvRange
    cubes: tuple[HsvRange, ...]


@dataclass(frozen=True)
class PreviewParams:
    trajectory: int
    """Index (in store order) of the trajectory shown in the preview GIF."""
    frames: int
    """Frames in the rgb | mask | segmentation grid."""
    gif_fps: float


ScaleName = Literal["tiny", "default", "paper"]
ComputeDType = Literal["float32", "bfloat16", "auto"]
"""``auto``: bfloat16 where the device that runs the model multiplies bfloat16 in hardware
(``intphys.runtime.native_bfloat16``), float32 elsewhere; resolved by ``load_params``."""


@dataclass(frozen=True)
class RenderParams:
    workers: int
    """Worker processes, one trajectory each at a time (one GL context each)."""
    threads_per_worker: int
    """llvmpipe rasteriser threads per worker (LP_NUM_THREADS); ignored on a GPU."""
    views: int
    image_size: dict[ScaleName, int]
    """Square image side in pixels, per scale."""
    cameras: dict[SceneName, CameraRigParams]
    appearance: AppearanceParams
    colour_prior: ColourPriorParams
    preview: PreviewParams

    def _validate(self, key: str) -> None:
        _positive(self.workers, f"{key}.workers")
        _positive(self.threads_per_worker, f"{key}.threads_per_worker")
        _positive(self.views, f"{key}.views")
        _require(self.image_size, typing.get_args(ScaleName), f"{key}.image_size")
        _require(self.cameras, SCENES, f"{key}.cameras")
        for name in typing.get_args(ScaleName):
            if self.image_size[name] < 8:
                raise ConfigError(f"{key}.image_size.{name}: expected an integer >= 8, got {self.image_size[name]}")
        if len(self.appearance.cube_rgb) != len(self.colour_prior.cubes):
            raise ConfigError(
                f"{key}.colour_prior.cubes: {len(self.colour_prior.cubes)} ranges for "
                f"{len(self.appearance.cube_rgb)} cube colours in {key}.appearance.cube_rgb"
            )
        _positive(self.preview.frames, f"{key}.preview.frames")
        _positive(self.preview.gif_fps, f"{key}.preview.gif_fps")
        if self.preview.trajectory < 0:
            raise ConfigError(f"{key}.preview.trajectory: expected an integer >= 0, got {self.preview.trajectory}")


SSIM_WINDOW = 7
"""Side of the patch SSIM loss's Gaussian window (sigma 1.5; the metric's is 11, which
would leave a 12-pixel patch two values a side)."""


@dataclass(frozen=True)
class PerceptionSizeParams:
    """Model size and training budget of the perception module at one scale."""

    width: int
    """Hidden width of the fully connected ResNet (paper: 512)."""
    blocks: int
    """ResNet blocks (paper: 5)."""
    combine_block: int
    """Features of the input views are mean-pooled after this many blocks (pixelNeRF: 3)."""
    steps: int
    """Optimiser steps."""
    batch_frames: int
    """Frames (scenes) per step; each is encoded from its input views."""
    rays_per_frame: int
    """Rays per frame, drawn from its target views (paper: 1024 per batch)."""
    samples_per_ray: int
    """Stratified (coarse) samples per ray between the bounds (paper: 64)."""
    fine_samples_per_ray: int
    """Samples drawn from the coarse weights (NeRF's hierarchical sampling) and evaluated
    with the coarse ones by the same field; 0: coarse only (pixelNeRF: 16 + 64 more)."""
    learning_rate: float
    """Adam's (paper: 1e-4; the CPU default's short run uses a larger one)."""
    val_every: int
    """Steps between validation checks (and learning-rate decisions)."""
    checkpoint_every: int
    eval_frames_per_trajectory: int
    """Frames per test trajectory whose held-out views are rendered for the metrics."""
    compute_dtype: ComputeDType
    """Precision of the encoder's convolutions and the MLP's products and activations, in
    training and everywhere the model runs after (weights, compositing and losses stay
    float32); ``auto`` as ``ComputeDType`` says, for ``perception.device``."""
    ssim_weight: float
    """Weight of the patch SSIM loss, 1 - SSIM of rendered ``perception.ssim_patch``-pixel
    patches of the target views (as 3D Gaussian splatting's D-SSIM term); 0: L2 alone."""
    ssim_patches: int
    """Patches per frame for that loss, drawn out of ``rays_per_frame`` (the step's cost
    stays); every ray, patch or not, enters the L2 loss."""

    def _validate(self, key: str) -> None:
        for name in ("width", "blocks", "steps", "batch_frames", "rays_per_frame", "samples_per_ray",
                     "learning_rate", "val_every", "checkpoint_every", "eval_frames_per_trajectory"):  # fmt: skip
            _positive(getattr(self, name), f"{key}.{name}")
        _non_negative(self.ssim_weight, f"{key}.ssim_weight")
        _non_negative(self.ssim_patches, f"{key}.ssim_patches")
        if self.ssim_weight > 0 and self.ssim_patches == 0:
            raise ConfigError(f"{key}.ssim_patches: expected an integer > 0 with ssim_weight {self.ssim_weight}, got 0")
        if not 1 <= self.combine_block <= self.blocks:
            got = self.combine_block
            raise ConfigError(f"{key}.combine_block: expected an integer in [1, blocks={self.blocks}], got {got}")
        if self.fine_samples_per_ray < 0:
            raise ConfigError(f"{key}.fine_samples_per_ray: expected an integer >= 0, got {self.fine_samples_per_ray}")


@dataclass(frozen=True)
class PerceptionParams:
    device: Literal["cpu", "cuda", "auto"]
    """auto: cuda when available; resolved once, at the start of the stage."""
    threads: int
    """torch CPU threads."""
    input_views: tuple[int, ...]
    """Views the model is conditioned on; the others are the targets of the loss and of
    the held-out-view metrics."""
    encoder_weights: str
    """A local file of ResNet-34 weights (torchvision's state dict); empty: random
    initialisation. Nothing is ever downloaded."""
    bounds: dict[SceneName, tuple[float, float, float, float, float, float]]
    """xmin, xmax, ymin, ymax, zmin, zmax of the rendered volume; rays are sampled
    between where they enter and leave it (the near and far planes)."""
    mask_carving: dict[SceneName, bool]
    """Visual hull of the input masks: above the table, a point that projects onto the
    background of any input view has no density (the masks' foreground, dilated by one
    pixel, multiplies the field's density)."""
    pe_frequencies: int
    """Positional-encoding octaves (pixelNeRF: 6)."""
    pe_scale: float
    """Scene units to the encoding's unit (pixelNeRF's freq_factor)."""
    view_frame: bool
    """Also encode each point in every input view's camera frame, before the views are
    pooled (pixelNeRF's per-view code); false: the world-frame code alone."""
    ssim_patch: int
    """Side in pixels of the patch SSIM loss's patches (``sizes.<scale>.ssim_weight``),
    at least its 7 x 7 Gaussian window (sigma 1.5, as the metric's)."""
    lr_factor: float
    """Learning rate times this when validation stalls (paper: reduce by 80%)."""
    lr_patience: int
    """Validation checks without improvement before the reduction (paper: 3)."""
    label_loss_weight: float
    """Weight of the rendered-label cross-entropy against the masks."""
    foreground_fraction: float
    """Share of each frame's rays drawn from pixels whose mask is not background."""
    val_frame_stride: int
    """Every this-many-th frame of the training trajectories is held out for validation."""
    sizes: dict[ScaleName, PerceptionSizeParams]

    def _validate(self, key: str) -> None:
        _positive(self.threads, f"{key}.threads")
        if not self.input_views or len(set(self.input_views)) != len(self.input_views):
            raise ConfigError(f"{key}.input_views: expected distinct view indices, got {list(self.input_views)}")
        for name in ("pe_scale", "val_frame_stride", "lr_patience"):
            _positive(getattr(self, name), f"{key}.{name}")
        if self.pe_frequencies < 0:
            raise ConfigError(f"{key}.pe_frequencies: expected an integer >= 0, got {self.pe_frequencies}")
        if not 0 < self.lr_factor < 1:
            raise ConfigError(f"{key}.lr_factor: expected a number in (0, 1), got {self.lr_factor}")
        if self.label_loss_weight < 0:
            raise ConfigError(f"{key}.label_loss_weight: expected a number >= 0, got {self.label_loss_weight}")
        if not 0 <= self.foreground_fraction <= 1:
            raise ConfigError(f"{key}.foreground_fraction: expected a number in [0, 1], got {self.foreground_fraction}")
        _require(self.bounds, SCENES, f"{key}.bounds")
        _require(self.mask_carving, SCENES, f"{key}.mask_carving")
        _require(self.sizes, typing.get_args(ScaleName), f"{key}.sizes")
        if self.ssim_patch < SSIM_WINDOW:
            got = self.ssim_patch
            raise ConfigError(f"{key}.ssim_patch: expected an integer >= {SSIM_WINDOW} (the window), got {got}")
        for scale, size in self.sizes.items():
            if size.ssim_patches * self.ssim_patch**2 > size.rays_per_frame:
                raise ConfigError(
                    f"{key}.sizes.{scale}.ssim_patches: {size.ssim_patches} patches of {self.ssim_patch}^2 pixels "
                    f"exceed rays_per_frame {size.rays_per_frame}"
                )
        for scene in SCENES:
            b = self.bounds[scene]
            if not (b[0] < b[1] and b[2] < b[3] and b[4] < b[5]):
                want = "xmin < xmax, ymin < ymax, zmin < zmax"
                raise ConfigError(f"{key}.bounds.{scene}: expected {want}, got {list(b)}")


@dataclass(frozen=True)
class PointsPreviewParams:
    trajectory: int
    """Index (store order) of the trajectory whose point counts are plotted."""
    frames: int
    """Frames of the extracted-against-true PNG."""


@dataclass(frozen=True)
class PointsParams:
    """Point extraction from the trained field (the paper's "Sampling 3D points")."""

    workers: int
    """Processes, one trajectory at a time each."""
    threads_per_worker: int
    """torch CPU threads per worker."""
    occupancy_threshold: dict[SceneName, dict[ScaleName, float]]
    """A cell is kept when 1 - exp(-sigma * delta) exceeds this (paper: 0.99); per scale,
    since the tiny scale's few training steps leave a nearly transparent field, and per
    scene, since the default field's occupancy fades towards the top of the granular pile
    (README)."""
    cube_threshold: dict[ScaleName, float]
    """A cell the label head calls a cube is kept above this instead (scenes with cubes):
    the field under-fills a small cube half hidden by water (README)."""
    coarse_factor: int
    """Cells per block (along each axis) of the coarse pass; 1: query every hull cell."""
    coarse_occupancy: float
    """A block (and its neighbours) is queried in full when the occupancy at its centre,
    at the fine cell size, exceeds this or a keep bar of the scene (its threshold, its cube
    threshold), whichever is lowest."""
    min_points: int
    """Each object keeps at least this many points (or all it has)."""
    chunk: int
    """Points per query of the field."""
    cube_labels: Literal["head", "masks"]
    """Which cube a cube cell belongs to: the field's label head's answer, or the vote of
    the input views' colour-prior masks at its projection (the head knows only the cubes
    of the training trajectories)."""
    cube_vote_dilation: int
    """Pixels each cube's mask grows by, into pixels no cube holds, before the vote (0:
    none). A cell near a cube's edge may project just outside its silhouette, and there it
    casts no vote; anti-aliased renders' colour-prior masks lose the blended edge pixels
    too. Pixels two cubes grow into stay as they were."""
    regions: dict[SceneName, tuple[float, float, float, float, float, float]]
    """xmin, xmax, ymin, ymax, zmin, zmax of the grid; where the scene's fluid, cubes and
    grains can be."""
    grid: dict[SceneName, dict[ScaleName, tuple[int, int, int]]]
    """Cells along x, y, z (paper: 40^3 for the fluid scenes, 70^3 for GranularPush)."""
    fps_ratio: dict[SceneName, dict[ScaleName, float]]
    """Share of each object's occupied cells kept by farthest point sampling (paper: about
    5% for FluidPour, 10% for the others)."""
    preview: PointsPreviewParams

    def _validate(self, key: str) -> None:
        for name in ("workers", "threads_per_worker", "coarse_factor", "min_points", "chunk"):
            _positive(getattr(self, name), f"{key}.{name}")
        if self.cube_vote_dilation < 0:
            raise ConfigError(f"{key}.cube_vote_dilation: expected an integer >= 0, got {self.cube_vote_dilation}")
        if not 0 < self.coarse_occupancy < 1:
            raise ConfigError(f"{key}.coarse_occupancy: expected a number in (0, 1), got {self.coarse_occupancy}")
        _require(self.cube_threshold, typing.get_args(ScaleName), f"{key}.cube_threshold")
        for scale, t in self.cube_threshold.items():
            if not 0 < t < 1:
                raise ConfigError(f"{key}.cube_threshold.{scale}: expected a number in (0, 1), got {t}")
        _positive(self.preview.frames, f"{key}.preview.frames")
        if self.preview.trajectory < 0:
            raise ConfigError(f"{key}.preview.trajectory: expected an integer >= 0, got {self.preview.trajectory}")
        scales = typing.get_args(ScaleName)
        for name in ("regions", "grid", "fps_ratio", "occupancy_threshold"):
            _require(getattr(self, name), SCENES, f"{key}.{name}")
        for scene in SCENES:
            b = self.regions[scene]
            if not (b[0] < b[1] and b[2] < b[3] and b[4] < b[5]):
                want = "xmin < xmax, ymin < ymax, zmin < zmax"
                raise ConfigError(f"{key}.regions.{scene}: expected {want}, got {list(b)}")
            _require(self.grid[scene], scales, f"{key}.grid.{scene}")
            _require(self.fps_ratio[scene], scales, f"{key}.fps_ratio.{scene}")
            _require(self.occupancy_threshold[scene], scales, f"{key}.occupancy_threshold.{scene}")
            for scale in scales:
                t = self.occupancy_threshold[scene][scale]
                if not 0 < t < 1:
                    name = f"{key}.occupancy_threshold.{scene}.{scale}"
                    raise ConfigError(f"{name}: expected a number in (0, 1), got {t}")
                for n in self.grid[scene][scale]:
                    _positive(n, f"{key}.grid.{scene}.{scale}")
                r = self.fps_ratio[scene][scale]
                if not 0 < r <= 1:
                    raise ConfigError(f"{key}.fps_ratio.{scene}.{scale}: expected a number in (0, 1], got {r}")


@dataclass(frozen=True)
class DynamicsSizeParams:
    """Training budget of the dynamics module at one scale."""

    epochs: dict[SceneName, int]
    """Passes over the training windows (paper: 20, 30, 40)."""
    batch_size: int
    """Graphs (windows) per step (paper: 4)."""
    learning_rate: dict[SceneName, float]
    """Adam's, per scene (paper: 1e-4). At the default scale the rate never falls (three
    stalled checks do not come in so few steps), so it sets how far the last weights
    wander: FluidPour's and FluidCubeShake's are calmer at half GranularPush's (README)."""
    window_stride: int
    """A training window starts at every this-many-th frame of a trajectory."""
    val_every: int
    """Steps between validation checks (and learning-rate decisions)."""
    checkpoint_every: int
    val_trajectories_per_setting: int
    """Training trajectories of each setting held out for validation; 0 (when a setting
    has too few) validates on a fixed subset of the training windows."""

    def _validate(self, key: str) -> None:
        for name in ("batch_size", "window_stride", "val_every", "checkpoint_every"):
            _positive(getattr(self, name), f"{key}.{name}")
        if self.val_trajectories_per_setting < 0:
            got = self.val_trajectories_per_setting
            raise ConfigError(f"{key}.val_trajectories_per_setting: expected an integer >= 0, got {got}")
        for name in ("epochs", "learning_rate"):  # the per-scene tables
            table = getattr(self, name)
            _require(table, SCENES, f"{key}.{name}")
            for scene, v in table.items():
                _positive(v, f"{key}.{name}.{scene}")


@dataclass(frozen=True)
class DynamicsPreviewParams:
    trajectory: int
    """Index (store order) among the test trajectories of the one drawn in the GIF."""
    gif_fps: float


@dataclass(frozen=True)
class DynamicsParams:
    """The graph dynamics module (the paper's section 3.2 and Algorithm 1)."""

    device: Literal["cpu", "cuda", "auto"]
    threads: int
    supervision: Literal["points", "particles"]
    """points: the paper's setting, extracted points without correspondence, Chamfer loss;
    particles: the simulator's particles (subsampled by FPS to the extracted counts), with
    correspondence, velocity history and an MSE loss (DPI-Net), an upper bound."""
    history: int
    """n_s: past displacements the shapes' points carry (the extracted points carry zeros)."""
    hidden: int
    """Width of encoders, propagators and predictor (paper: 150)."""
    propagation_steps: int
    """L of Algorithm 1."""
    rollout_steps: int
    """Steps of a training rollout, each prediction fed back in (paper: 2)."""
    rotation_augment: dict[SceneName, bool]
    """Per scene: turn each training window by a random angle about the vertical axis
    (gravity is along -z, so the turned window is as physical)."""
    radius: dict[SceneName, dict[ScaleName, float]]
    """Neighbour radius delta (paper: 0.2, 0.15, 0.15, for 20-30 neighbours)."""
    spacing_d_min: dict[SceneName, dict[ScaleName, float]]
    """d_min of the spacing loss (paper: 0.08)."""
    shape_spacing: dict[ScaleName, float]
    """The shapes' points enter the graph thinned to one per cell of this side (0: all)."""
    spacing_weight: float
    """sigma of the spacing loss (paper: 10); 0 turns it off (the ablation)."""
    spacing_reduction: dict[SceneName, dict[ScaleName, Literal["sum", "mean"]]]
    """Per scene and scale: the spacing loss summed over an object's points (the paper's L_s) or
    divided by their count (the scale of the Chamfer's means, so Adam's second moment is
    not set by its rare spikes: docs/dynamics.md)."""
    centroid_weight: dict[SceneName, dict[ScaleName, float]]
    """Weight of the centroid term: per object, the squared distance between the mean of
    its predicted points and the mean of its next extracted points (no correspondence
    needed); 0 is the paper's loss."""
    frame_average: dict[SceneName, dict[ScaleName, int]]
    """Turns about the vertical axis each rollout step is averaged over (1: none; 4: the
    step is equivariant to quarter turns). Rollouts only: training is unchanged."""
    rollout_dtype: dict[SceneName, dict[ScaleName, ComputeDType]]
    """The precision of the rollouts' per-edge and node products (bfloat16: 2.5-3x faster
    steps on CPUs with AMX, README; ``auto`` as ``ComputeDType`` says, for
    ``dynamics.device``); training and its validation always run float32."""
    domain_clamp: bool
    """Rollouts keep the object points inside the simulation box (``scenes.<Scene>.domain_min``
    / ``domain_max``: the table top and walls the simulator holds its particles in), as
    the known shapes bound them; without it a point the network pushes through the table
    falls for ever. Rollouts only: training is unchanged."""
    shape_walls: dict[SceneName, bool]
    """Per scene: rollouts keep the object points off the known shapes' walls (their boxes,
    at each frame's pose): a point that would cross a wall stays at its face, a rigid object
    moves by its largest correction (``intphys.dynamics.walls``). Per scene because the
    validation rollouts disagree between scenes (README, "Shape walls"). Rollouts only:
    training is unchanged."""
    base_motion: dict[SceneName, dict[ScaleName, Literal["none", "nearest_shape"]]]
    """What an object point's predicted displacement is added to: none (the network's
    displacement is the whole step, the paper's) or the known next displacement of the
    nearest shape point, which the network then corrects (and sees as an input)."""
    particle_history: dict[ScaleName, Literal["tracked", "none"]]
    """With ``supervision: particles`` only: the tracked points' displacement history:
    ``tracked``, their own past displacements (DPI-Net's; an open-loop step feeds its
    error back through it), or ``none``, zero as the extracted points' (the inputs ours
    has: the upper bound then differs from ours only in its points and its loss)."""
    particle_noise: dict[ScaleName, float]
    """With ``supervision: particles`` and ``particle_history: tracked`` only: the std
    (scene units) of the random walk added to each training window's first positions and
    displacement history (GNS's training noise), so the model learns to correct the
    errors its own open-loop predictions feed back through the history; 0: none. The
    extracted points carry no history."""
    lr_factor: float
    lr_patience: int
    sizes: dict[ScaleName, DynamicsSizeParams]
    preview: DynamicsPreviewParams

    def _validate(self, key: str) -> None:
        _require(self.particle_noise, typing.get_args(ScaleName), f"{key}.particle_noise")
        _require(self.particle_history, typing.get_args(ScaleName), f"{key}.particle_history")
        for scale, v in self.particle_noise.items():
            _non_negative(v, f"{key}.particle_noise.{scale}")
        for name in ("threads", "history", "hidden", "propagation_steps", "rollout_steps", "lr_patience"):
            _positive(getattr(self, name), f"{key}.{name}")
        if self.spacing_weight < 0:
            raise ConfigError(f"{key}.spacing_weight: expected a number >= 0, got {self.spacing_weight}")
        if not 0 < self.lr_factor < 1:
            raise ConfigError(f"{key}.lr_factor: expected a number in (0, 1), got {self.lr_factor}")
        _positive(self.preview.gif_fps, f"{key}.preview.gif_fps")
        if self.preview.trajectory < 0:
            raise ConfigError(f"{key}.preview.trajectory: expected an integer >= 0, got {self.preview.trajectory}")
        scales = typing.get_args(ScaleName)
        _require(self.sizes, scales, f"{key}.sizes")
        _require(self.shape_spacing, scales, f"{key}.shape_spacing")
        for scale in scales:
            if self.shape_spacing[scale] < 0:
                got = self.shape_spacing[scale]
                raise ConfigError(f"{key}.shape_spacing.{scale}: expected a number >= 0, got {got}")
        _require(self.rotation_augment, SCENES, f"{key}.rotation_augment")
        _require(self.shape_walls, SCENES, f"{key}.shape_walls")
        # per scene and scale; the values of those without a check are checked by their type (the loader)
        for name, check in (("radius", _positive), ("spacing_d_min", _positive), ("centroid_weight", _non_negative),
                            ("frame_average", _positive), ("rollout_dtype", None), ("base_motion", None),
                            ("spacing_reduction", None)):  # fmt: skip
            table = getattr(self, name)
            _require(table, SCENES, f"{key}.{name}")
            for scene in SCENES:
                _require(table[scene], scales, f"{key}.{name}.{scene}")
                for scale in scales if check is not None else ():
                    check(table[scene][scale], f"{key}.{name}.{scene}.{scale}")


@dataclass(frozen=True)
class BaselinesSizeParams:
    """Model size and training budget of the baselines at one scale."""

    latent: int
    """Size of the one latent vector per scene state (NeRF-dy, AE)."""
    nerf_width: int
    """Width of NeRF-dy's decoder (a fully connected ResNet, like ours)."""
    nerf_blocks: int
    steps: int
    """Optimiser steps of the representation (encoder and decoder, per-frame reconstruction)."""
    batch_frames: int
    rays_per_frame: int
    """NeRF-dy's rays per frame; the AE decodes its target views in full."""
    samples_per_ray: int
    learning_rate: float
    dynamics_steps: int
    """Optimiser steps of the latent dynamics model, after the representation."""
    dynamics_batch: int
    dynamics_rollout_steps: int
    """Steps of each training rollout of the latent dynamics (each prediction fed back)."""
    dynamics_learning_rate: float
    val_every: int
    checkpoint_every: int

    def _validate(self, key: str) -> None:
        for f in dataclasses.fields(self):
            _positive(getattr(self, f.name), f"{key}.{f.name}")


@dataclass(frozen=True)
class BaselinesParams:
    """NeRF-dy and the GQN-like autoencoder (the paper's section 4 "Baselines")."""

    device: Literal["cpu", "cuda", "auto"]
    threads: int
    encoder_channels: tuple[int, ...]
    """Channels of the per-view CNN's stride-2 convolutions."""
    dynamics_hidden: int
    """Width of the latent dynamics MLP (3 layers)."""
    lr_factor: float
    lr_patience: int
    sizes: dict[ScaleName, BaselinesSizeParams]

    def _validate(self, key: str) -> None:
        _positive(self.threads, f"{key}.threads")
        _positive(self.dynamics_hidden, f"{key}.dynamics_hidden")
        _positive(self.lr_patience, f"{key}.lr_patience")
        if not self.encoder_channels:
            raise ConfigError(f"{key}.encoder_channels: expected at least one layer")
        for i, c in enumerate(self.encoder_channels):
            _positive(c, f"{key}.encoder_channels[{i}]")
        if not 0 < self.lr_factor < 1:
            raise ConfigError(f"{key}.lr_factor: expected a number in (0, 1), got {self.lr_factor}")
        _require(self.sizes, typing.get_args(ScaleName), f"{key}.sizes")


@dataclass(frozen=True)
class WidePusherParams:
    width_scales: tuple[float, ...]
    """Pusher widths, in multiples of the trained one (paper: 2 and 5)."""
    trajectories: dict[ScaleName, int]
    """The first this-many InD test trajectories are simulated again with each width
    (same seeds: same piles and pushes)."""

    def _validate(self, key: str) -> None:
        if not self.width_scales:
            raise ConfigError(f"{key}.width_scales: expected at least one width")
        for i, w in enumerate(self.width_scales):
            _positive(w, f"{key}.width_scales[{i}]")
        _require(self.trajectories, typing.get_args(ScaleName), f"{key}.trajectories")
        for scale, n in self.trajectories.items():
            _positive(n, f"{key}.trajectories.{scale}")


@dataclass(frozen=True)
class EvaluateParams:
    """The evaluate stage and the extra experiments it reports."""

    wide_pusher: WidePusherParams
    gif_fps: float
    gif_trajectory: int
    """Index among the InD (and OoD) test trajectories of the one in the comparison GIFs."""

    def _validate(self, key: str) -> None:
        _positive(self.gif_fps, f"{key}.gif_fps")
        if self.gif_trajectory < 0:
            raise ConfigError(f"{key}.gif_trajectory: expected an integer >= 0, got {self.gif_trajectory}")


@dataclass(frozen=True)
class UpperBoundParams:
    """The correspondence upper bound: the dynamics module trained on the simulator's
    particles, tracked, with an MSE loss (DPI-Net's setting, ``dynamics.supervision:
    particles``), beside ours, for the scenes listed: the ``train_upper_bound@<Scene>``
    and ``upper_bound_report@<Scene>`` stages exist for those only (none by default: each
    costs a dynamics training)."""

    scenes: tuple[SceneName, ...]

    def _validate(self, key: str) -> None:
        twice = sorted({s for s in self.scenes if self.scenes.count(s) > 1})
        if twice:
            raise ConfigError(f"{key}.scenes: {', '.join(twice)} listed twice")


@dataclass(frozen=True)
class Params:
    """The whole params file; stages read ``scale_params`` and their own section."""

    scale: Literal["tiny", "default", "paper"]
    seed: int
    scales: dict[ScaleName, ScaleParams]
    units: UnitsParams
    split: SplitParams
    scenes: ScenesParams
    simulate: SimulateParams
    render: RenderParams
    perception: PerceptionParams
    points: PointsParams
    dynamics: DynamicsParams
    baselines: BaselinesParams
    evaluate: EvaluateParams
    upper_bound: UpperBoundParams
    source: str = field(default="params.yaml", compare=False)
    resolved: tuple[str, ...] = field(default=(), compare=False)
    """The dotted keys whose ``auto`` precision ``load_params`` resolved, each with its value."""

    @property
    def scale_params(self) -> ScaleParams:
        return self.scales[self.scale]

    def resolved_here(self) -> list[str]:
        """The entries of ``resolved`` for this scale: the precisions the stages run with."""
        return [r for r in self.resolved if self.scale in r.split(":")[0].split(".")]

    def _validate(self, key: str) -> None:
        if self.scale not in self.scales:
            raise ConfigError(f"scale: {self.scale!r} has no entry under scales ({', '.join(self.scales)})")
        if self.seed < 0:
            raise ConfigError(f"seed: expected an integer >= 0, got {self.seed}")
        _validate_scenes(self)
        views = self.render.views
        for i, v in enumerate(self.perception.input_views):
            if not 0 <= v < views:
                raise ConfigError(f"perception.input_views[{i}]: {v} is not a view (render.views is {views})")
        if len(self.perception.input_views) == views:
            raise ConfigError("perception.input_views: every view is an input; no view is left for the loss")
        cubes = max(st.cubes for st in self.scenes.FluidCubeShake.settings.values())
        if cubes > len(self.render.appearance.cube_rgb):
            raise ConfigError(
                f"render.appearance.cube_rgb: {len(self.render.appearance.cube_rgb)} colours, but "
                f"scenes.FluidCubeShake.settings has up to {cubes} cubes"
            )


# --- scene checks that need several sections -----------------------------------------
def scaled_spacing(base_spacing: float, count_scale: float) -> float:
    """Particle spacing at a count scale: fewer, larger particles fill the same volume."""
    return base_spacing * count_scale ** (-1.0 / 3.0)


def _validate_scenes(p: Params) -> None:
    t = p.simulate.wall_thickness
    for scene in SCENES:
        sc = p.scenes.get(scene)
        key = f"scenes.{scene}"
        _positive(sc.particle_spacing, f"{key}.particle_spacing")
        if sc.settle_s < 0:
            raise ConfigError(f"{key}.settle_s: expected a number >= 0, got {sc.settle_s}")
        for i, name in enumerate("xyz"):
            if sc.domain_min[i] >= sc.domain_max[i]:
                raise ConfigError(f"{key}.domain_min: {name} must be below domain_max's {name}")
        if sc.domain_min[2] != 0:
            raise ConfigError(f"{key}.domain_min: z must be 0 (the table top), got {sc.domain_min[2]}")
        for i in range(2):
            _positive(sc.table_size_xy[i], f"{key}.table_size_xy")
        missing = [s for s in SETTINGS if s not in sc.settings]
        if missing:
            raise ConfigError(f"{key}.settings: missing {', '.join(missing)} (the paper's table has all five)")
        for setting, st in sc.settings.items():
            skey = f"{key}.settings.{setting}"
            for name, value in dataclasses.asdict(st).items():
                values = value if isinstance(value, (tuple, list)) else [value]
                for v in values:
                    _positive(v, f"{skey}.{name}")
            if scene == "FluidPour":
                cup = st.cup_size_xyz
                inner = (cup[0] - 2 * t) * (cup[1] - 2 * t) * (cup[2] - t)
                water = st.water_particles * sc.particle_spacing**3
                if min(cup[:2]) <= 2 * t or water > inner:
                    raise ConfigError(
                        f"{skey}.water_particles: {st.water_particles} particles fill {water:.3f} units^3, "
                        f"more than the cup's inner {max(inner, 0):.3f} units^3 (cup_size_xyz {list(cup)})"
                    )
            elif scene == "FluidCubeShake":
                x, y = st.container_size_xy
                inner = (x - 2 * t) * (y - 2 * t) * (sc.container_height - t)
                water = st.water_particles * sc.particle_spacing**3 + st.cubes * sc.cube_size**3
                if min(x, y) <= 2 * t or water > inner:
                    raise ConfigError(
                        f"{skey}.water_particles: water and cubes fill {water:.3f} units^3, more than the "
                        f"container's inner {max(inner, 0):.3f} units^3 (container_size_xy {[x, y]})"
                    )
                if st.cubes * sc.cube_size**2 > (x - 2 * t) * (y - 2 * t):
                    raise ConfigError(f"{skey}.cubes: {st.cubes} cubes of size {sc.cube_size} do not fit side by side")
        if scene in PAPER_ACTION_RANGES_CM:
            _check_action_ranges(scene, sc.actions)
        if scene == "FluidCubeShake":
            _positive(sc.container_height, f"{key}.container_height")
            _positive(sc.cube_size, f"{key}.cube_size")
            _positive(sc.cube_density_ratio, f"{key}.cube_density_ratio")
            _positive(sc.actions.max_step_cm, f"{key}.actions.max_step_cm")
            _ordered(sc.actions.segment_s, f"{key}.actions.segment_s", positive=True)
        if scene == "FluidPour":
            _ordered(sc.actions.tilt_deg, f"{key}.actions.tilt_deg")
            if sc.actions.tilt_deg[0] < 0 or sc.actions.tilt_deg[1] > 180:
                raise ConfigError(
                    f"{key}.actions.tilt_deg: expected a range within [0, 180], got {list(sc.actions.tilt_deg)}"
                )
            _ordered(sc.actions.tilt_segment_s, f"{key}.actions.tilt_segment_s", positive=True)
        if scene == "GranularPush":
            a = sc.actions
            hx, hy = sc.table_size_xy[0] / 2, sc.table_size_xy[1] / 2
            for name, reg in (("actions.push_region_xy", a.push_region_xy), ("pile_region_xy", sc.pile_region_xy)):
                if not (-hx <= reg[0] < reg[1] <= hx and -hy <= reg[2] < reg[3] <= hy):
                    raise ConfigError(
                        f"{key}.{name}: expected xmin < xmax within [{-hx}, {hx}] and ymin < ymax within "
                        f"[{-hy}, {hy}] (the table), got {list(reg)}"
                    )
            _ordered(a.push_length, f"{key}.actions.push_length", positive=True)
            _positive(a.speed_units_per_s, f"{key}.actions.speed_units_per_s")
            _positive(a.travel_s, f"{key}.actions.travel_s")
            _positive(a.lift_height, f"{key}.actions.lift_height")
            _positive(sc.pile_aspect, f"{key}.pile_aspect")
            _positive(sc.pusher_width_scale, f"{key}.pusher_width_scale")
            for v in sc.pusher_size_xyz:
                _positive(v, f"{key}.pusher_size_xyz")


def _check_action_ranges(scene: str, actions: Any) -> None:
    prefix = "cup" if scene == "FluidPour" else "container"
    for axis, (lo, hi) in PAPER_ACTION_RANGES_CM[scene].items():
        name = f"{prefix}_{axis}_cm"
        got = getattr(actions, name)
        if got[0] > got[1] or got[0] < lo - 1e-9 or got[1] > hi + 1e-9:
            raise ConfigError(
                f"scenes.{scene}.actions.{name}: expected a range within the paper's action table "
                f"[{lo}, {hi}] cm, got {list(got)}"
            )


# --- generic typed conversion ---------------------------------------------------------
def _require(mapping: dict, names: typing.Iterable[str], key: str) -> None:
    """Every one of ``names`` is a key of ``mapping`` (a table per scene or per scale)."""
    for name in names:
        if name not in mapping:
            raise ConfigError(f"{key}.{name}: missing")


def _positive(value: float, key: str) -> None:
    if not value > 0:
        raise ConfigError(f"{key}: expected a number > 0, got {value}")


def _non_negative(value: float, key: str) -> None:
    if not value >= 0:
        raise ConfigError(f"{key}: expected a number >= 0, got {value}")


def _ordered(rng: tuple[float, float], key: str, positive: bool = False) -> None:
    if rng[0] > rng[1] or (positive and rng[0] <= 0):
        need = "0 < min <= max" if positive else "min <= max"
        raise ConfigError(f"{key}: expected [min, max] with {need}, got {list(rng)}")


def _suggest(name: str, known: typing.Iterable[str]) -> str:
    close = difflib.get_close_matches(str(name), list(known), n=1, cutoff=0.5)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _type_name(tp: Any) -> str:
    origin = get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    if origin in (tuple, list):
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_type_name(args[0])}"
        return (
            f"a list of {len(args)} numbers" if all(a in (int, float) for a in args) else f"a list of {len(args)} items"
        )
    if origin is dict:
        return "a mapping"
    if dataclasses.is_dataclass(tp):
        return "a mapping"
    return {int: "an integer", float: "a number", bool: "true or false", str: "a string"}.get(tp, str(tp))


def _convert(tp: Any, value: Any, key: str) -> Any:
    origin = get_origin(tp)
    if origin is Literal:
        choices = get_args(tp)
        if value not in choices:
            raise ConfigError(f"{key}: expected {_type_name(tp)}, got {value!r}{_suggest(value, map(str, choices))}")
        return value
    if origin in (types.UnionType, typing.Union):
        errors = []
        for arm in get_args(tp):
            try:
                return _convert(arm, value, key)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0])
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, key)
    if origin is dict:
        ktype, vtype = get_args(tp)
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping, got {value!r}")
        out = {}
        for k, v in value.items():
            sub = f"{key}.{k}"
            if get_origin(ktype) is Literal and k not in get_args(ktype):
                raise ConfigError(
                    f"{sub}: unknown key; expected one of {', '.join(get_args(ktype))}{_suggest(k, get_args(ktype))}"
                )
            out[k] = _convert(vtype, v, sub)
        return out
    if origin in (tuple, list):
        args = get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected {_type_name(tp)}, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{key}: expected {_type_name(tp)}, got {len(value)} items: {list(value)!r}")
        return tuple(_convert(a, v, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True)))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return int(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        if not math.isfinite(float(value)):
            raise ConfigError(f"{key}: expected a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    raise TypeError(f"unsupported config type {tp!r} at {key}")


def _build(cls: type, data: Any, key: str) -> Any:
    where = key or "the top level"
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init and f.name not in ("source", "resolved")}
    for k in data:
        if k not in fields:
            dotted = f"{key}.{k}" if key else str(k)
            raise ConfigError(f"{dotted}: unknown key{_suggest(k, fields)}")
    kwargs = {}
    for name, f in fields.items():
        dotted = f"{key}.{name}" if key else name
        if name not in data:
            if f.default is not dataclasses.MISSING:
                continue
            raise ConfigError(f"{dotted}: missing (expected {_type_name(hints[name])})")
        kwargs[name] = _convert(hints[name], data[name], dotted)
    obj = cls(**kwargs)
    validate = getattr(obj, "_validate", None)
    if validate is not None:
        validate(key)
    return obj


def read_yaml(path: str | Path) -> Any:
    """YAML 1.2, as DVC reads params (ruamel, safe)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such params file")
    yaml = YAML(typ="safe", pure=True)
    yaml.version = (1, 2)
    try:
        return yaml.load(path.read_text())
    except YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML: {e}") from None


def load_params(path: str | Path = "params.yaml", *, precisions: bool = True) -> Params:
    """Load and check the whole params file; raises ConfigError naming file and key.
    ``precisions=False`` leaves every ``auto`` precision as it is, for the stages that run
    no torch (simulate, render): resolving them imports torch, about 3 s a process."""
    data = read_yaml(path)
    try:
        params = _build(Params, data, "")
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
    params = dataclasses.replace(params, source=str(path))
    return resolve_auto_dtypes(params) if precisions else params


def resolve_auto_dtypes(p: Params, native: Callable[[str], bool] | None = None) -> Params:
    """``p`` with every ``auto`` precision replaced by bfloat16 or float32, as ``native``
    (default ``intphys.runtime.native_bfloat16``) says of the device of its section (for
    ``dynamics.rollout_dtype`` the CPU, where the stages roll out), and each replaced key
    named in ``resolved``. Resolved once, here, so that every stage on a
    machine (training, extraction, the baselines, the report) sees the same precision, and
    a checkpoint records the one it was trained in."""
    from intphys.runtime import native_bfloat16, torch_device

    native = native or native_bfloat16
    cache: dict[str, str] = {}

    def pick(device_setting: str) -> str:
        device = torch_device(device_setting)
        if device not in cache:
            cache[device] = "bfloat16" if native(device) else "float32"
        return cache[device]

    resolved = []
    sizes = dict(p.perception.sizes)
    for scale, size in sizes.items():
        if size.compute_dtype == "auto":
            sizes[scale] = dataclasses.replace(size, compute_dtype=pick(p.perception.device))
            resolved.append(f"perception.sizes.{scale}.compute_dtype: {sizes[scale].compute_dtype}")
    table = {scene: dict(row) for scene, row in p.dynamics.rollout_dtype.items()}
    for scene, row in table.items():
        for scale, value in row.items():
            if value == "auto":  # for the CPU whatever dynamics.device is: the stages roll out there
                row[scale] = pick("cpu")
                resolved.append(f"dynamics.rollout_dtype.{scene}.{scale}: {row[scale]}")
    if not resolved:
        return p
    return dataclasses.replace(
        p, perception=dataclasses.replace(p.perception, sizes=sizes),
        dynamics=dataclasses.replace(p.dynamics, rollout_dtype=table), resolved=tuple(resolved),
    )  # fmt: skip
