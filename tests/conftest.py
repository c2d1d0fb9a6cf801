"""Shared fixtures: a tiny 2D scene (a water column and a sand cylinder, ~130 particles)."""

from __future__ import annotations

import sys

import pytest

import jaxsand  # noqa: F401  (first: it sets XLA's CPU options before jax starts)

if sys.version_info >= (3, 11):
    import tomllib
else:
    import tomli as tomllib

TINY_SCENE = """\
name = "tiny"

[domain]
dim = 2
lower = [0.0, 0.0]
upper = [0.6, 0.4]
spacing = 0.02

[time]
duration = 0.06
frame_every = 0.02

[[body]]
material = "water"
shape = "box"
lower = [0.0, 0.0]
upper = [0.2, 0.2]

[[body]]
material = "sand"
shape = "cylinder"
center = [0.4, 0.0]
radius = 0.05
height = 0.1
"""


@pytest.fixture
def tiny_toml(tmp_path):
    """Path of the tiny scene written as a TOML file."""
    path = tmp_path / "tiny.toml"
    path.write_text(TINY_SCENE)
    return path


@pytest.fixture
def tiny_dict():
    """The tiny scene as a fresh dict (safe to modify)."""
    return tomllib.loads(TINY_SCENE)
