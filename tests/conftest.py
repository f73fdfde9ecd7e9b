"""Shared fixtures: Taichi is initialised once per test session, on the CPU."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from intphys.config import Params, load_params

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def taichi_cpu():
    from intphys.sim.run import init_taichi

    init_taichi("cpu", 1)


@pytest.fixture(scope="session")
def params() -> Params:
    """The shipped params at the tiny scale."""
    return dataclasses.replace(load_params(REPO / "params.yaml"), scale="tiny")


def at_scale(p: Params, **scale_fields) -> Params:
    """params with fields of the active scale replaced (e.g. particle_count_scale)."""
    scales = dict(p.scales)
    scales[p.scale] = dataclasses.replace(scales[p.scale], **scale_fields)
    return dataclasses.replace(p, scales=scales)
