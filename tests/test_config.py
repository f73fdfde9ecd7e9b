"""Tests of the strict params loader ``intphys.config.load_params``.

Each test copies the repo's ``params.yaml`` into ``tmp_path``, changes it (through ruamel's
round-trip loader, or by editing the text where the YAML spelling itself is under test) and
checks the loaded values or the exact ``ConfigError`` message. Nothing here simulates.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import re
from collections.abc import Callable
from io import StringIO
from pathlib import Path
from typing import Any

import pytest
from ruamel.yaml import YAML

from intphys.config import PAPER_ACTION_RANGES_CM, SETTINGS, ConfigError, Params, load_params

REPO_PARAMS = Path(__file__).resolve().parents[1] / "params.yaml"


# --- helpers ----------------------------------------------------------------------------
def _yaml() -> YAML:
    yaml = YAML()  # round-trip: keeps comments and flow style
    yaml.version = (1, 2)
    yaml.width = 200
    return yaml


@functools.cache
def _shipped_round_trip() -> Any:
    """params.yaml through the round-trip loader, parsed once: each test mutates a deep copy
    (the parse is 0.19 s, a third of a test here)."""
    return _yaml().load(REPO_PARAMS.read_text())


def write_params(tmp_path: Path, mutate: Callable[[Any], None] | None = None) -> Path:
    """Copy params.yaml into tmp_path, applying ``mutate`` to its round-trip data first."""
    data = copy.deepcopy(_shipped_round_trip())
    if mutate is not None:
        mutate(data)
    buf = StringIO()
    yaml = _yaml()
    yaml.version = None  # no "%YAML 1.2" directive: the file should look like the shipped one
    yaml.dump(data, buf)
    path = tmp_path / "params.yaml"
    path.write_text(buf.getvalue())
    return path


def write_text(tmp_path: Path, key: str, literal: str) -> Path:
    """Copy params.yaml into tmp_path with the value of the one line ``key: ...`` spelt ``literal``."""
    text, n = re.subn(rf"^(\s*{re.escape(key)}:) [^\s#]+", rf"\g<1> {literal}", REPO_PARAMS.read_text(), flags=re.M)
    assert n == 1, f"{key!r} should occur once in params.yaml"
    path = tmp_path / "params.yaml"
    path.write_text(text)
    return path


def set_key(dotted: str, value: Any) -> Callable[[Any], None]:
    """A mutation that sets a dotted key (which must exist already) to value."""

    def mutate(data: Any) -> None:
        *parents, last = dotted.split(".")
        node = data
        for part in parents:
            node = node[part]
        assert last in node, f"{dotted} is not in params.yaml"
        node[last] = value

    return mutate


def rename_key(dotted: str, new_name: str) -> Callable[[Any], None]:
    """A mutation that renames the last part of a dotted key, keeping its value and position."""

    def mutate(data: Any) -> None:
        *parents, last = dotted.split(".")
        node = data
        for part in parents:
            node = node[part]
        keys = list(node)
        pos = keys.index(last)
        value = node.pop(last)
        node.insert(pos, new_name, value)

    return mutate


def delete_key(dotted: str) -> Callable[[Any], None]:
    def mutate(data: Any) -> None:
        *parents, last = dotted.split(".")
        node = data
        for part in parents:
            node = node[part]
        del node[last]

    return mutate


def load_error(path: Path) -> str:
    """Load path, expecting a ConfigError whose message starts with the file's name."""
    with pytest.raises(ConfigError) as info:
        load_params(path)
    message = str(info.value)
    assert message.startswith(f"{path}: "), message
    return message


def snapshot(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() if p.is_file() else b"<dir>" for p in sorted(root.rglob("*"))}


# --- the shipped file and its scales ------------------------------------------------------
def test_shipped_params_load():
    params = load_params(REPO_PARAMS)
    assert isinstance(params, Params)
    assert params.source == str(REPO_PARAMS)
    assert params.scale in ("tiny", "default", "paper")
    assert isinstance(params.seed, int) and params.seed >= 0
    assert params.simulate.arch in ("cpu", "gpu")
    assert params.simulate.workers >= 1
    assert isinstance(params.simulate.solver.lambda_relaxation, float)
    assert set(params.scales) == {"tiny", "default", "paper"}


def test_round_trip_copy_loads_equal_to_shipped(tmp_path):
    assert load_params(write_params(tmp_path)) == load_params(REPO_PARAMS)


def test_params_are_frozen():
    params = load_params(REPO_PARAMS)
    with pytest.raises(dataclasses.FrozenInstanceError):
        params.seed = 1  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        params.simulate.solver.iterations = 1  # type: ignore[misc]


def test_scale_resolves_through_scale_params():
    params = load_params(REPO_PARAMS)
    assert params.scale_params is params.scales[params.scale]


def test_default_scale_values(tmp_path):
    params = load_params(write_params(tmp_path, set_key("scale", "default")))
    assert params.scale_params is params.scales["default"]
    assert params.scale_params.settings == tuple(SETTINGS)
    assert params.scale_params.trajectories_per_setting == 8
    assert params.scale_params.frames_per_trajectory == 60
    assert params.scale_params.particle_count_scale == 0.25


@pytest.mark.parametrize("scale", ["tiny", "default", "paper"])
def test_each_scale_loads(tmp_path, scale):
    params = load_params(write_params(tmp_path, set_key("scale", scale)))
    assert params.scale == scale
    assert params.scale_params == params.scales[scale]
    assert params.scale_params.trajectories_per_setting > 0
    assert 0 < params.scale_params.particle_count_scale <= 1


def test_tiny_scale_values(tmp_path):
    sp = load_params(write_params(tmp_path, set_key("scale", "tiny"))).scale_params
    assert sp.settings == ("Env1", "Extrapolate")
    assert sp.trajectories_per_setting == 2
    assert sp.frames_per_trajectory == 12
    assert sp.particle_count_scale == 0.08


def test_paper_scale_is_the_papers_size(tmp_path):
    sp = load_params(write_params(tmp_path, set_key("scale", "paper"))).scale_params
    assert sp.settings == ("Env1", "Env2", "Env3", "Env4", "Extrapolate")
    assert len(sp.settings) == 5
    assert sp.trajectories_per_setting == 100
    assert len(sp.settings) * sp.trajectories_per_setting == 500
    assert sp.frames_per_trajectory == 300
    assert sp.particle_count_scale == 1.0


def test_unknown_scale_name(tmp_path):
    message = load_error(write_params(tmp_path, set_key("scale", "huge")))
    assert "scale: expected one of 'tiny', 'default', 'paper', got 'huge'" in message


# --- the paper's supplementary table -------------------------------------------------------
FLUID_POUR_TABLE = {
    # setting: (X2, Y2, Z2 cup), (X1, Y1, Z1 container), water particles
    "Env1": ((0.53, 0.53, 1.24), (1.35, 1.35, 0.74), 5125),
    "Env2": ((0.53, 0.81, 1.24), (1.35, 1.35, 0.74), 5125),
    "Env3": ((0.81, 0.53, 1.24), (1.35, 1.35, 0.74), 6125),
    "Env4": ((0.81, 0.81, 1.24), (1.35, 1.35, 0.74), 5375),
    "Extrapolate": ((0.81, 0.81, 1.24), (1.35, 1.35, 0.74), 7625),
}
FLUID_CUBE_SHAKE_TABLE = {
    # setting: (X1, Y1 container), cubes, water particles
    "Env1": ((0.88, 0.88), 1, 2173),
    "Env2": ((0.88, 1.32), 1, 3322),
    "Env3": ((1.32, 0.88), 2, 3322),
    "Env4": ((1.32, 1.32), 2, 4858),
    "Extrapolate": ((1.32, 1.32), 3, 4983),
}
GRANULAR_PUSH_TABLE = {"Env1": 2197, "Env2": 4032, "Env3": 5832, "Env4": 9261, "Extrapolate": 12167}


def test_fluid_pour_table_is_the_papers():
    settings = load_params(REPO_PARAMS).scenes.FluidPour.settings
    assert list(settings) == list(FLUID_POUR_TABLE)
    got = {k: (s.cup_size_xyz, s.container_size_xyz, s.water_particles) for k, s in settings.items()}
    assert got == FLUID_POUR_TABLE


def test_fluid_cube_shake_table_is_the_papers():
    settings = load_params(REPO_PARAMS).scenes.FluidCubeShake.settings
    assert list(settings) == list(FLUID_CUBE_SHAKE_TABLE)
    got = {k: (s.container_size_xy, s.cubes, s.water_particles) for k, s in settings.items()}
    assert got == FLUID_CUBE_SHAKE_TABLE


def test_granular_push_table_is_the_papers():
    settings = load_params(REPO_PARAMS).scenes.GranularPush.settings
    assert {k: s.granular_particles for k, s in settings.items()} == GRANULAR_PUSH_TABLE


def test_action_ranges_are_the_papers():
    scenes = load_params(REPO_PARAMS).scenes
    pour, shake = scenes.FluidPour.actions, scenes.FluidCubeShake.actions
    assert {a: getattr(pour, f"cup_{a}_cm") for a in "xyz"} == PAPER_ACTION_RANGES_CM["FluidPour"]
    assert {a: getattr(shake, f"container_{a}_cm") for a in "xyz"} == PAPER_ACTION_RANGES_CM["FluidCubeShake"]
    assert PAPER_ACTION_RANGES_CM == {
        "FluidPour": {"x": (-29.11, -12.66), "y": (42.00, 60.00), "z": (-7.78, 7.78)},
        "FluidCubeShake": {"x": (-3.25, 42.25), "y": (19.25, 19.25), "z": (-24.50, 24.00)},
    }


# --- YAML 1.2 ------------------------------------------------------------------------------
def test_exponent_without_dot_is_a_float(tmp_path):
    path = write_text(tmp_path, "lambda_relaxation", "1e-3")
    assert "lambda_relaxation: 1e-3 " in path.read_text()
    value = load_params(path).simulate.solver.lambda_relaxation
    assert type(value) is float
    assert value == 0.001


def test_exponent_for_an_integer_key_is_refused(tmp_path):
    # 1e3 is a float in YAML 1.2, not an integer
    path = write_text(tmp_path, "iterations", "1e3")
    message = load_error(path)
    assert "simulate.solver.iterations: expected an integer, got 1000.0" in message


@pytest.mark.parametrize("word", ["no", "yes", "off", "on", "n", "y"])
def test_yaml_1_1_booleans_are_strings(tmp_path, word):
    path = write_text(tmp_path, "arch", word)
    assert re.search(rf"^  arch: {word}\s", path.read_text(), re.M)
    with pytest.raises(ConfigError, match=rf"simulate\.arch: expected one of 'cpu', 'gpu', got '{word}'"):
        load_params(path)


def test_true_is_still_a_boolean(tmp_path):
    path = write_text(tmp_path, "arch", "true")
    with pytest.raises(ConfigError, match=r"simulate\.arch: expected one of 'cpu', 'gpu', got True"):
        load_params(path)


# --- unknown keys ----------------------------------------------------------------------------
def test_unknown_top_level_key(tmp_path):
    path = write_params(tmp_path, rename_key("seed", "seeed"))
    with pytest.raises(ConfigError, match=r"seeed: unknown key \(did you mean 'seed'\?\)"):
        load_params(path)
    message = load_error(path)
    assert message == f"{path}: seeed: unknown key (did you mean 'seed'?)"


def test_unknown_top_level_key_alongside_known(tmp_path):
    path = write_params(tmp_path, lambda d: d.insert(2, "seeed", 1))
    assert load_error(path) == f"{path}: seeed: unknown key (did you mean 'seed'?)"


@pytest.mark.parametrize(
    ("dotted", "typo", "suggestion"),
    [
        ("simulate.solver.iterations", "iteratons", "iterations"),
        ("simulate.workers", "worker", "workers"),
        ("units.cm_per_unit", "cm_per_units", "cm_per_unit"),
        ("scales.tiny.frame_dt_s", "frame_dt", "frame_dt_s"),
        ("scenes.FluidPour.settings.Env1.water_particles", "water_particle", "water_particles"),
        ("scenes.GranularPush.actions.push_length", "push_lenght", "push_length"),
    ],
)
def test_unknown_nested_key(tmp_path, dotted, typo, suggestion):
    path = write_params(tmp_path, rename_key(dotted, typo))
    wrong = dotted.rsplit(".", 1)[0] + "." + typo
    with pytest.raises(ConfigError, match=re.escape(f"{wrong}: unknown key (did you mean '{suggestion}'?)")):
        load_params(path)


def test_unknown_key_without_close_match_has_no_suggestion(tmp_path):
    path = write_params(tmp_path, lambda d: d["simulate"]["solver"].insert(0, "zzz", 1))
    assert load_error(path) == f"{path}: simulate.solver.zzz: unknown key"


def test_unknown_scene_name(tmp_path):
    path = write_params(tmp_path, rename_key("scenes.FluidPour", "FluidPoor"))
    with pytest.raises(ConfigError, match=re.escape("scenes.FluidPoor: unknown key (did you mean 'FluidPour'?)")):
        load_params(path)


@pytest.mark.parametrize("scene", ["FluidPour", "FluidCubeShake", "GranularPush"])
def test_unknown_setting_in_scene_table(tmp_path, scene):
    path = write_params(tmp_path, rename_key(f"scenes.{scene}.settings.Extrapolate", "Env5"))
    expected = f"scenes.{scene}.settings.Env5: unknown key; expected one of Env1, Env2, Env3, Env4, Extrapolate"
    with pytest.raises(ConfigError, match=re.escape(expected)):
        load_params(path)


def test_unknown_setting_in_scale(tmp_path):
    path = write_params(tmp_path, set_key("scales.tiny.settings", ["Env1", "Env5"]))
    expected = "scales.tiny.settings[1]: expected one of 'Env1', 'Env2', 'Env3', 'Env4', 'Extrapolate', got 'Env5'"
    with pytest.raises(ConfigError, match=re.escape(expected)):
        load_params(path)


def test_unknown_scale_entry(tmp_path):
    path = write_params(tmp_path, rename_key("scales.tiny", "tinny"))
    with pytest.raises(ConfigError, match=re.escape("scales.tinny: unknown key; expected one of tiny, default, paper")):
        load_params(path)


def test_setting_listed_twice_in_scale(tmp_path):
    path = write_params(tmp_path, set_key("scales.tiny.settings", ["Env1", "Env1"]))
    with pytest.raises(ConfigError, match=re.escape("scales.tiny.settings: a setting is listed twice")):
        load_params(path)


def test_scale_with_no_settings(tmp_path):
    path = write_params(tmp_path, set_key("scales.tiny.settings", []))
    with pytest.raises(ConfigError, match=re.escape("scales.tiny.settings: expected at least one setting")):
        load_params(path)


# --- wrong types -----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("dotted", "value", "expected"),
    [
        ("simulate.workers", "two", "simulate.workers: expected an integer, got 'two'"),
        ("simulate.workers", 2.0, "simulate.workers: expected an integer, got 2.0"),
        ("seed", "0", "seed: expected an integer, got '0'"),
        (
            "scenes.FluidPour.settings.Env1.water_particles",
            5125.5,
            "scenes.FluidPour.settings.Env1.water_particles: expected an integer, got 5125.5",
        ),
        ("units.cm_per_unit", "25 cm", "units.cm_per_unit: expected a number, got '25 cm'"),
        ("simulate.solver", [1, 2], "simulate.solver: expected a mapping, got [1, 2]"),
        ("scenes.FluidPour.settings", [1], "scenes.FluidPour.settings: expected a mapping, got [1]"),
        (
            "scenes.FluidPour.actions.cup_x_cm",
            -20.0,
            "scenes.FluidPour.actions.cup_x_cm: expected a list of 2 numbers, got -20.0",
        ),
        ("scales.tiny.settings", "Env1", "scales.tiny.settings: expected a list of one of"),
        (
            "dynamics.rotation_augment.FluidPour",
            "no",
            "dynamics.rotation_augment.FluidPour: expected true or false, got 'no'",
        ),
    ],
)
def test_wrong_type(tmp_path, dotted, value, expected):
    path = write_params(tmp_path, set_key(dotted, value))
    with pytest.raises(ConfigError, match=re.escape(expected)):
        load_params(path)


@pytest.mark.parametrize(
    ("dotted", "value", "expected"),
    [
        (
            "scenes.FluidPour.settings.Env1.cup_size_xyz",
            [0.53, 0.53],
            "scenes.FluidPour.settings.Env1.cup_size_xyz: expected a list of 3 numbers, got 2 items: [0.53, 0.53]",
        ),
        (
            "scenes.FluidCubeShake.settings.Env2.container_size_xy",
            [0.88, 1.32, 1.0],
            "scenes.FluidCubeShake.settings.Env2.container_size_xy: expected a list of 2 numbers, got 3 items",
        ),
        (
            "scenes.GranularPush.actions.push_region_xy",
            [-2.0, 2.0],
            "scenes.GranularPush.actions.push_region_xy: expected a list of 4 numbers, got 2 items",
        ),
        (
            "scenes.FluidPour.settings.Env1.cup_size_xyz",
            [0.53, "wide", 1.24],
            "scenes.FluidPour.settings.Env1.cup_size_xyz[1]: expected a number, got 'wide'",
        ),
    ],
)
def test_list_of_wrong_length_or_items(tmp_path, dotted, value, expected):
    path = write_params(tmp_path, set_key(dotted, value))
    with pytest.raises(ConfigError, match=re.escape(expected)):
        load_params(path)


@pytest.mark.parametrize(
    ("dotted", "expected"),
    [
        ("scales.default.frame_dt_s", "scales.default.frame_dt_s: expected a number, got True"),
        ("simulate.workers", "simulate.workers: expected an integer, got True"),
        ("split.train_fraction", "split.train_fraction: expected a number, got True"),
        (
            "scenes.FluidPour.settings.Env1.cup_size_xyz",
            "scenes.FluidPour.settings.Env1.cup_size_xyz: expected a list of 3 numbers, got True",
        ),
    ],
)
def test_bool_where_a_number_is_expected(tmp_path, dotted, expected):
    path = write_params(tmp_path, set_key(dotted, True))
    with pytest.raises(ConfigError, match=re.escape(expected)):
        load_params(path)


def test_bool_inside_a_list_of_numbers(tmp_path):
    path = write_params(tmp_path, set_key("scenes.FluidPour.settings.Env1.cup_size_xyz", [0.53, False, 1.24]))
    expected = "scenes.FluidPour.settings.Env1.cup_size_xyz[1]: expected a number, got False"
    with pytest.raises(ConfigError, match=re.escape(expected)):
        load_params(path)


@pytest.mark.parametrize("literal", [".inf", "-.inf", ".nan"])
def test_non_finite_number(tmp_path, literal):
    path = write_text(tmp_path, "gravity_units_per_s2", literal)
    with pytest.raises(ConfigError, match=r"units\.gravity_units_per_s2: expected a finite number"):
        load_params(path)


def test_integer_is_accepted_where_a_number_is_expected(tmp_path):
    params = load_params(write_params(tmp_path, set_key("units.cm_per_unit", 25)))
    assert params.units.cm_per_unit == 25.0
    assert type(params.units.cm_per_unit) is float


# --- impossible values -----------------------------------------------------------------------
@pytest.mark.parametrize(
    ("dotted", "value", "expected"),
    [
        ("simulate.workers", 0, "simulate.workers: expected a number > 0, got 0"),
        ("upper_bound.scenes", ["GranularPush", "FluidPour", "GranularPush"],
         "upper_bound.scenes: GranularPush listed twice"),
        ("simulate.threads_per_worker", -1, "simulate.threads_per_worker: expected a number > 0, got -1"),
        (
            "scales.tiny.trajectories_per_setting",
            -1,
            "scales.tiny.trajectories_per_setting: expected a number > 0, got -1",
        ),
        ("scales.paper.frames_per_trajectory", 0, "scales.paper.frames_per_trajectory: expected a number > 0, got 0"),
        ("scales.default.frame_dt_s", 0.0, "scales.default.frame_dt_s: expected a number > 0, got 0.0"),
        (
            "scenes.FluidPour.settings.Env1.water_particles",
            0,
            "scenes.FluidPour.settings.Env1.water_particles: expected a number > 0, got 0",
        ),
        (
            "scenes.FluidCubeShake.settings.Env3.cubes",
            0,
            "scenes.FluidCubeShake.settings.Env3.cubes: expected a number > 0, got 0",
        ),
        (
            "scenes.GranularPush.settings.Env4.granular_particles",
            -9261,
            "scenes.GranularPush.settings.Env4.granular_particles: expected a number > 0, got -9261",
        ),
        ("scenes.FluidPour.particle_spacing", 0.0, "scenes.FluidPour.particle_spacing: expected a number > 0, got 0.0"),
        ("simulate.solver.iterations", 0, "simulate.solver.iterations: expected a number > 0, got 0"),
        ("simulate.solver.xsph_viscosity", -0.05, "simulate.solver.xsph_viscosity: expected a number >= 0, got -0.05"),
        ("simulate.solver.cfl", 1.5, "simulate.solver.cfl: expected a number in (0, 1], got 1.5"),
        ("seed", -1, "seed: expected an integer >= 0, got -1"),
        (
            "scales.tiny.particle_count_scale",
            1.5,
            "scales.tiny.particle_count_scale: expected a number in (0, 1], got 1.5",
        ),
        (
            "scales.tiny.particle_count_scale",
            0.0,
            "scales.tiny.particle_count_scale: expected a number in (0, 1], got 0.0",
        ),
        ("split.train_fraction", 1.0, "split.train_fraction: expected a number in (0, 1), got 1.0"),
        ("split.train_fraction", 0.0, "split.train_fraction: expected a number in (0, 1), got 0.0"),
        ("scenes.FluidPour.settle_s", -0.1, "scenes.FluidPour.settle_s: expected a number >= 0, got -0.1"),
        (
            "scenes.GranularPush.domain_min",
            [-2.5, -2.5, 0.5],
            "scenes.GranularPush.domain_min: z must be 0 (the table top), got 0.5",
        ),
        (
            "scenes.FluidPour.actions.tilt_deg",
            [0.0, 200.0],
            "scenes.FluidPour.actions.tilt_deg: expected a range within [0, 180], got [0.0, 200.0]",
        ),
        ("dynamics.shape_spacing.default", -0.1, "dynamics.shape_spacing.default: expected a number >= 0, got -0.1"),
        ("perception.ssim_patch", 5, "perception.ssim_patch: expected an integer >= 7 (the window), got 5"),
        (
            "perception.sizes.default.ssim_weight",
            -0.1,
            "perception.sizes.default.ssim_weight: expected a number >= 0, got -0.1",
        ),
        (
            "perception.sizes.default.ssim_patches",
            3,
            "perception.sizes.default.ssim_patches: 3 patches of 12^2 pixels exceed rays_per_frame 256",
        ),
        (
            "dynamics.centroid_weight.FluidCubeShake.default",
            -1.0,
            "dynamics.centroid_weight.FluidCubeShake.default: expected a number >= 0, got -1.0",
        ),
        (
            "dynamics.frame_average.GranularPush.default",
            0,
            "dynamics.frame_average.GranularPush.default: expected a number > 0, got 0",
        ),
        (
            "dynamics.frame_average.GranularPush.tiny",
            2.5,
            "dynamics.frame_average.GranularPush.tiny: expected an integer, got 2.5",
        ),
        (
            "dynamics.rollout_dtype.GranularPush.default",
            "float16",
            "dynamics.rollout_dtype.GranularPush.default: expected one of 'float32', 'bfloat16', 'auto', got 'float16'",
        ),
        (
            "dynamics.base_motion.FluidCubeShake.default",
            "nearest",
            "dynamics.base_motion.FluidCubeShake.default: expected one of 'none', 'nearest_shape', got 'nearest'",
        ),
        (
            "dynamics.sizes.default.learning_rate.GranularPush",
            0.0,
            "dynamics.sizes.default.learning_rate.GranularPush: expected a number > 0, got 0.0",
        ),
        (
            "dynamics.spacing_reduction.GranularPush.default",
            "median",
            "dynamics.spacing_reduction.GranularPush.default: expected one of 'sum', 'mean', got 'median'",
        ),
        (
            "points.cube_threshold.tiny",
            0.0,
            "points.cube_threshold.tiny: expected a number in (0, 1), got 0.0",
        ),
        (
            "points.occupancy_threshold.GranularPush.default",
            1.0,
            "points.occupancy_threshold.GranularPush.default: expected a number in (0, 1), got 1.0",
        ),
        (
            "scenes.FluidCubeShake.actions.segment_s",
            [0.8, 0.35],
            "scenes.FluidCubeShake.actions.segment_s: expected [min, max] with 0 < min <= max, got [0.8, 0.35]",
        ),
        (
            "render.appearance.shape_opacity.FluidPour",
            0.0,
            "render.appearance.shape_opacity.FluidPour: expected a number in (0, 1], got 0.0",
        ),
        (
            "render.appearance.shape_opacity.GranularPush",
            1.5,
            "render.appearance.shape_opacity.GranularPush: expected a number in (0, 1], got 1.5",
        ),
        (
            "render.appearance.supersampling.FluidPour",
            2,
            "render.appearance.supersampling.FluidPour: expected an odd integer in [1, 7], got 2",
        ),
        ("points.cube_vote_dilation", -1, "points.cube_vote_dilation: expected an integer >= 0, got -1"),
    ],
)
def test_impossible_value(tmp_path, dotted, value, expected):
    path = write_params(tmp_path, set_key(dotted, value))
    with pytest.raises(ConfigError, match=re.escape(expected)):
        load_params(path)


def test_shape_opacity_needs_every_scene(tmp_path):
    path = write_params(tmp_path, delete_key("render.appearance.shape_opacity.FluidCubeShake"))
    with pytest.raises(ConfigError, match=re.escape("render.appearance.shape_opacity.FluidCubeShake: missing")):
        load_params(path)


def test_shape_walls_need_every_scene(tmp_path):
    path = write_params(tmp_path, delete_key("dynamics.shape_walls.GranularPush"))
    with pytest.raises(ConfigError, match=re.escape("dynamics.shape_walls.GranularPush: missing")):
        load_params(path)
    path = write_params(tmp_path, set_key("dynamics.shape_walls", True))  # the bool before 2026-12-24
    with pytest.raises(ConfigError, match=re.escape("dynamics.shape_walls: expected a mapping, got True")):
        load_params(path)


def test_zero_in_a_size_list(tmp_path):
    path = write_params(tmp_path, set_key("scenes.FluidPour.settings.Env2.container_size_xyz", [1.35, 0.0, 0.74]))
    expected = "scenes.FluidPour.settings.Env2.container_size_xyz: expected a number > 0, got 0.0"
    with pytest.raises(ConfigError, match=re.escape(expected)):
        load_params(path)


def test_missing_setting_in_scene_table(tmp_path):
    path = write_params(tmp_path, delete_key("scenes.GranularPush.settings.Env3"))
    expected = "scenes.GranularPush.settings: missing Env3 (the paper's table has all five)"
    with pytest.raises(ConfigError, match=re.escape(expected)):
        load_params(path)


def test_selected_scale_without_an_entry(tmp_path):
    def mutate(data):
        data["scale"] = "paper"
        del data["scales"]["paper"]

    path = write_params(tmp_path, mutate)
    with pytest.raises(ConfigError, match=re.escape("scale: 'paper' has no entry under scales (tiny, default)")):
        load_params(path)


# --- capacity of cups and containers ---------------------------------------------------------
def test_fluid_pour_water_more_than_the_cup(tmp_path):
    path = write_params(tmp_path, set_key("scenes.FluidPour.settings.Env1.water_particles", 50000))
    message = load_error(path)
    assert "scenes.FluidPour.settings.Env1.water_particles: 50000 particles fill" in message
    assert "more than the cup's inner" in message
    assert "(cup_size_xyz [0.53, 0.53, 1.24])" in message


def test_fluid_pour_cup_thinner_than_its_walls(tmp_path):
    path = write_params(tmp_path, set_key("scenes.FluidPour.settings.Env4.cup_size_xyz", [0.05, 0.81, 1.24]))
    with pytest.raises(ConfigError, match=r"scenes\.FluidPour\.settings\.Env4\.water_particles: .*more than the cup"):
        load_params(path)


def test_fluid_cube_shake_water_more_than_the_container(tmp_path):
    path = write_params(tmp_path, set_key("scenes.FluidCubeShake.settings.Env1.water_particles", 20000))
    message = load_error(path)
    assert "scenes.FluidCubeShake.settings.Env1.water_particles: water and cubes fill" in message
    assert "more than the container's inner" in message
    assert "(container_size_xy [0.88, 0.88])" in message


def test_fluid_cube_shake_cubes_do_not_fit(tmp_path):
    path = write_params(tmp_path, set_key("scenes.FluidCubeShake.settings.Env1.cubes", 8))
    with pytest.raises(ConfigError, match=re.escape("scenes.FluidCubeShake.settings.Env1.cubes: 8 cubes of size 0.3")):
        load_params(path)


def test_shipped_water_fits_with_room():
    # the shipped table passes the capacity checks; tripling FluidPour Env1's water would not
    params = load_params(REPO_PARAMS)
    sc, t = params.scenes.FluidPour, params.simulate.wall_thickness
    st = sc.settings["Env1"]
    inner = (st.cup_size_xyz[0] - 2 * t) * (st.cup_size_xyz[1] - 2 * t) * (st.cup_size_xyz[2] - t)
    assert st.water_particles * sc.particle_spacing**3 < inner < 3 * st.water_particles * sc.particle_spacing**3


# --- action ranges outside the paper's table ------------------------------------------------
@pytest.mark.parametrize(
    ("dotted", "value", "paper"),
    [
        ("scenes.FluidPour.actions.cup_x_cm", [-40, -12.66], "[-29.11, -12.66]"),
        ("scenes.FluidPour.actions.cup_y_cm", [42.0, 61.0], "[42.0, 60.0]"),
        ("scenes.FluidPour.actions.cup_z_cm", [7.0, -7.0], "[-7.78, 7.78]"),
        ("scenes.FluidCubeShake.actions.container_z_cm", [-24.5, 24.5], "[-24.5, 24.0]"),
        ("scenes.FluidCubeShake.actions.container_x_cm", [-4.0, 42.25], "[-3.25, 42.25]"),
        ("scenes.FluidCubeShake.actions.container_y_cm", [19.0, 19.25], "[19.25, 19.25]"),
    ],
)
def test_action_range_outside_the_papers_table(tmp_path, dotted, value, paper):
    path = write_params(tmp_path, set_key(dotted, value))
    message = load_error(path)
    expected = f"{dotted}: expected a range within the paper's action table {paper} cm, got {[float(v) for v in value]}"
    assert expected in message


def test_action_range_narrower_than_the_papers_is_allowed(tmp_path):
    path = write_params(tmp_path, set_key("scenes.FluidPour.actions.cup_x_cm", [-20.0, -15.0]))
    assert load_params(path).scenes.FluidPour.actions.cup_x_cm == (-20.0, -15.0)


@pytest.mark.parametrize(
    ("dotted", "value"),
    [
        ("scenes.GranularPush.actions.push_region_xy", [-3.0, 2.0, -2.0, 2.0]),
        ("scenes.GranularPush.actions.push_region_xy", [-2.0, 2.0, -2.0, 2.6]),
        ("scenes.GranularPush.actions.push_region_xy", [1.0, -1.0, -2.0, 2.0]),
        ("scenes.GranularPush.pile_region_xy", [-0.4, 0.4, -2.6, 0.4]),
    ],
)
def test_granular_region_outside_the_table(tmp_path, dotted, value):
    path = write_params(tmp_path, set_key(dotted, value))
    expected = (
        f"{dotted}: expected xmin < xmax within [-2.5, 2.5] and ymin < ymax within [-2.5, 2.5] (the table), "
        f"got {[float(v) for v in value]}"
    )
    with pytest.raises(ConfigError, match=re.escape(expected)):
        load_params(path)


# --- missing keys, files and bad YAML ---------------------------------------------------------
@pytest.mark.parametrize(
    ("dotted", "expected"),
    [
        ("seed", "seed: missing (expected an integer)"),
        ("split", "split: missing (expected a mapping)"),
        ("simulate.arch", "simulate.arch: missing (expected one of 'cpu', 'gpu')"),
        ("simulate.solver.cfl", "simulate.solver.cfl: missing (expected a number)"),
        (
            "scenes.FluidCubeShake.container_height",
            "scenes.FluidCubeShake.container_height: missing (expected a number)",
        ),
        (
            "scenes.FluidPour.settings.Env3.cup_size_xyz",
            "scenes.FluidPour.settings.Env3.cup_size_xyz: missing (expected a list of 3 numbers)",
        ),
        ("scales.tiny.settings", "scales.tiny.settings: missing (expected a list of one of"),
        ("dynamics.rotation_augment.GranularPush", "dynamics.rotation_augment.GranularPush: missing"),
        ("dynamics.centroid_weight.FluidPour.paper", "dynamics.centroid_weight.FluidPour.paper: missing"),
        ("dynamics.frame_average.FluidCubeShake", "dynamics.frame_average.FluidCubeShake: missing"),
        ("dynamics.rollout_dtype.FluidPour.tiny", "dynamics.rollout_dtype.FluidPour.tiny: missing"),
        ("dynamics.base_motion.GranularPush.tiny", "dynamics.base_motion.GranularPush.tiny: missing"),
        ("dynamics.base_motion", "dynamics.base_motion: missing"),
        ("dynamics.sizes.default.learning_rate.FluidPour", "dynamics.sizes.default.learning_rate.FluidPour: missing"),
        ("points.cube_labels", "points.cube_labels: missing (expected one of 'head', 'masks')"),
        ("points.occupancy_threshold.GranularPush", "points.occupancy_threshold.GranularPush: missing"),
        ("points.cube_threshold.default", "points.cube_threshold.default: missing"),
        ("points.occupancy_threshold.FluidPour.paper", "points.occupancy_threshold.FluidPour.paper: missing"),
    ],
)
def test_missing_key(tmp_path, dotted, expected):
    path = write_params(tmp_path, delete_key(dotted))
    with pytest.raises(ConfigError, match=re.escape(expected)):
        load_params(path)


def test_missing_params_file(tmp_path):
    path = tmp_path / "nope" / "params.yaml"
    with pytest.raises(ConfigError, match=re.escape(f"{path}: no such params file")):
        load_params(path)
    assert not path.parent.exists()


def test_directory_is_not_a_params_file(tmp_path):
    with pytest.raises(ConfigError, match=re.escape(f"{tmp_path}: no such params file")):
        load_params(tmp_path)


@pytest.mark.parametrize(
    "text",
    [
        "scale: [default\n",
        "scale: default\n  seed: 0\n bad: indent\n",
        "scale: default\nscale: tiny\n",  # duplicate key
        "a: b: c\n",
        "scale: 'default\n",
    ],
)
def test_invalid_yaml(tmp_path, text):
    path = tmp_path / "params.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=re.escape(f"{path}: not valid YAML: ")):
        load_params(path)


@pytest.mark.parametrize(("text", "got"), [("", "None"), ("- 1\n- 2\n", "[1, 2]"), ("just text\n", "'just text'")])
def test_top_level_not_a_mapping(tmp_path, text, got):
    path = tmp_path / "params.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=re.escape(f"{path}: the top level: expected a mapping, got {got}")):
        load_params(path)


def test_error_names_the_file_given(tmp_path):
    (tmp_path / "conf").mkdir()
    path = tmp_path / "conf" / "other.yaml"
    path.write_text(re.sub(r"^seed: \d+", "seed: -3", REPO_PARAMS.read_text(), flags=re.M))
    assert load_error(path) == f"{path}: seed: expected an integer >= 0, got -3"


def test_config_error_is_a_value_error():
    assert issubclass(ConfigError, ValueError)


# --- the loader writes nothing ---------------------------------------------------------------
@pytest.mark.parametrize(
    "mutate",
    [
        rename_key("seed", "seeed"),
        set_key("simulate.workers", 0),
        set_key("scenes.FluidPour.settings.Env1.water_particles", 50000),
        delete_key("units"),
    ],
    ids=["unknown-key", "impossible-value", "capacity", "missing-key"],
)
def test_failing_load_writes_nothing(tmp_path, monkeypatch, mutate):
    path = write_params(tmp_path, mutate)
    monkeypatch.chdir(tmp_path)
    before = snapshot(tmp_path)
    with pytest.raises(ConfigError):
        load_params(path)
    with pytest.raises(ConfigError):
        load_params("params.yaml")  # relative to the working directory, as stages call it
    assert snapshot(tmp_path) == before


def test_failing_load_on_bad_yaml_or_missing_file_writes_nothing(tmp_path, monkeypatch):
    (tmp_path / "params.yaml").write_text("scale: [default\n")
    monkeypatch.chdir(tmp_path)
    before = snapshot(tmp_path)
    with pytest.raises(ConfigError):
        load_params("params.yaml")
    with pytest.raises(ConfigError):
        load_params("missing.yaml")
    assert snapshot(tmp_path) == before


def test_successful_load_writes_nothing(tmp_path, monkeypatch):
    path = write_params(tmp_path)
    monkeypatch.chdir(tmp_path)
    before = snapshot(tmp_path)
    load_params("params.yaml")
    load_params(path)
    assert snapshot(tmp_path) == before


# --- auto precisions: resolved once, by the device --------------------------------------
def _raw_params(path: Path = REPO_PARAMS) -> Params:
    from intphys.config import _build, read_yaml

    return _build(Params, read_yaml(path), "")


@pytest.mark.parametrize("native, dtype", [(True, "bfloat16"), (False, "float32")])
def test_auto_precisions_resolve_by_the_device_and_are_named(native, dtype):
    from intphys.config import resolve_auto_dtypes

    raw = _raw_params()
    assert raw.perception.sizes["default"].compute_dtype == "auto"  # the shipped default
    asked = []
    p = resolve_auto_dtypes(raw, native=lambda device: asked.append(device) or native)
    assert asked and set(asked) <= {"cpu", "cuda"}  # once per device, not per key
    assert len(asked) == len(set(asked))
    assert p.perception.sizes["default"].compute_dtype == dtype
    assert p.perception.sizes["tiny"].compute_dtype == "float32"  # explicit values stay
    assert p.perception.sizes["paper"].compute_dtype == "float32"
    for scene in ("FluidCubeShake", "GranularPush"):
        assert p.dynamics.rollout_dtype[scene]["default"] == dtype
        assert p.dynamics.rollout_dtype[scene]["paper"] == "float32"
    assert p.dynamics.rollout_dtype["FluidPour"]["default"] == "float32"
    assert f"perception.sizes.default.compute_dtype: {dtype}" in p.resolved
    assert f"dynamics.rollout_dtype.GranularPush.default: {dtype}" in p.resolved
    assert not any("FluidPour" in r or ".paper" in r for r in p.resolved)
    # nothing else moves: with every auto written out as resolved, the same params
    explicit = dataclasses.replace(
        raw, perception=dataclasses.replace(raw.perception, sizes=p.perception.sizes),
        dynamics=dataclasses.replace(raw.dynamics, rollout_dtype=p.dynamics.rollout_dtype),
    )  # fmt: skip
    assert explicit == p
    assert resolve_auto_dtypes(explicit, native=lambda d: pytest.fail("asked with nothing to resolve")) is explicit


def test_auto_rollout_precision_is_the_cpus_whatever_the_dynamics_device():
    """The stages roll out on the CPU (the model moved there after training), so a GPU
    with bfloat16 must not pick it for a CPU that would emulate it."""
    from intphys.config import resolve_auto_dtypes

    raw = _raw_params()
    on_gpu = dataclasses.replace(raw, perception=dataclasses.replace(raw.perception, device="cuda"),
                                 dynamics=dataclasses.replace(raw.dynamics, device="cuda"))  # fmt: skip
    p = resolve_auto_dtypes(on_gpu, native=lambda device: device == "cuda")
    assert p.perception.sizes["default"].compute_dtype == "bfloat16"  # trained on the GPU
    assert p.dynamics.rollout_dtype["GranularPush"]["default"] == "float32"
    assert "dynamics.rollout_dtype.GranularPush.default: float32" in p.resolved


def test_load_params_resolves_auto_with_this_machines_probe(monkeypatch):
    import intphys.runtime as runtime

    monkeypatch.setattr(runtime, "native_bfloat16", lambda device="cpu": True)
    assert load_params(REPO_PARAMS).perception.sizes["default"].compute_dtype == "bfloat16"
    monkeypatch.setattr(runtime, "native_bfloat16", lambda device="cpu": False)
    p = load_params(REPO_PARAMS)
    assert p.perception.sizes["default"].compute_dtype == "float32"
    assert p.dynamics.rollout_dtype["GranularPush"]["default"] == "float32"


def test_load_params_without_precisions_leaves_auto_and_asks_nothing(monkeypatch):
    import intphys.runtime as runtime

    monkeypatch.setattr(runtime, "native_bfloat16", lambda device="cpu": pytest.fail("asked"))
    p = load_params(REPO_PARAMS, precisions=False)
    assert p.perception.sizes["default"].compute_dtype == "auto" and p.resolved == ()
    assert p.dynamics.rollout_dtype["GranularPush"]["default"] == "auto"
    assert p == _raw_params()  # nothing else differs from the file
