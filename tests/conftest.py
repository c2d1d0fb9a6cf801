"""Shared fixtures: a tiny 2D scene (a water column and a sand cylinder, ~130 particles)."""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import pytest

# XLA's persistent compilation cache, shared by the test workers and the processes they start
# (notebook kernels, the CLI): a program that two of them compile is compiled once. Set before
# jax starts; JAX_COMPILATION_CACHE_DIR given outside wins.
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR", str(Path(tempfile.gettempdir()) / f"jaxsand-xla-{os.getuid()}")
)

import jaxsand  # noqa: E402, F401  (first of the project: it sets XLA's CPU options before jax starts)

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
