"""The parameters a fit can learn: their names in a scene file, their Params leaves, their units,
and the transforms that let an optimiser move them freely.

An optimiser steps in an unconstrained coordinate u; a ``Transform`` maps u to the parameter's
value and back. Cohesion (and permeability) are positive and span decades, so u = log(value/unit)
and one step changes them by a share of themselves; the friction angle lives in an interval, so
u is the logit of its place in (lower, upper). Values are in the scene file's units (degrees,
Pa, m²); ``Parameter.to_leaf`` turns them into the Params leaf's (radians, Pa, m²).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxsand.core.params import Params, leaf, with_leaf


class Log(NamedTuple):
    """value = unit · exp(u), for a positive parameter; ``unit`` [the value's units] sets u = 0."""

    unit: float = 1.0

    def forward(self, u):
        return self.unit * jnp.exp(u)

    def inverse(self, value):
        return jnp.log(jnp.asarray(value) / self.unit)

    def check(self, name: str, value: float) -> None:
        if not value > 0.0:
            raise ValueError(
                f"{name} starts at {value:g}, but it is fitted on a log scale and must start "
                f"above 0: give a start with --init {name}=VALUE (e.g. {name}=100)"
            )


class Bounded(NamedTuple):
    """value = lower + (upper − lower) · sigmoid(u), for a parameter inside (lower, upper)."""

    lower: float
    upper: float

    def forward(self, u):
        return self.lower + (self.upper - self.lower) * jax.nn.sigmoid(u)

    def inverse(self, value):
        s = (jnp.asarray(value) - self.lower) / (self.upper - self.lower)
        return jnp.log(s) - jnp.log1p(-s)

    def check(self, name: str, value: float) -> None:
        if not self.lower < value < self.upper:
            raise ValueError(
                f"{name} starts at {value:g}, outside the interval ({self.lower:g}, "
                f"{self.upper:g}) it is fitted in; give a start inside it with --init"
            )


class Parameter(NamedTuple):
    """A fittable parameter: its scene-file ``name`` and ``unit``, its Params ``path``, the
    factor from the scene's unit to the leaf's (``to_leaf``: π/180 for degrees), its
    ``transform``, the secant gradient's half-step (``secant_absolute`` in the scene's unit and
    ``secant_relative``, a share of the value: ``secant_half_step``), and whether it acts only in
    ``porous`` sand."""

    name: str
    path: str
    unit: str
    to_leaf: float
    transform: Log | Bounded
    secant_absolute: float
    secant_relative: float
    porous: bool = False

    def secant_half_step(self, value):
        """The half-step h of the secant gradient at ``value`` (scene units; traced or not):
        max(secant_relative · |v|, min(secant_absolute, 0.8 |v|)), the steps over which the sand
        model's gradients are checked (±1° of φ; ±10 % of c, ±20 Pa below 200 Pa, at most 80 %
        of c; ±10 % of κ), docs/fitting.md."""
        v = jnp.abs(value)
        return jnp.maximum(self.secant_relative * v, jnp.minimum(self.secant_absolute, 0.8 * v))

    def value(self, params: Params) -> float:
        """The parameter's value in ``params``, in the scene file's unit."""
        return float(leaf(params, self.path)) / self.to_leaf

    def set(self, params: Params, value) -> Params:
        """``params`` with this parameter at ``value`` (scene units; traced or not)."""
        return with_leaf(params, self.path, value * self.to_leaf)


PARAMETERS = {
    "friction_angle": Parameter(
        "friction_angle",
        "sand.friction_angle",
        "deg",
        math.pi / 180.0,
        Bounded(5.0, 60.0),
        secant_absolute=1.0,
        secant_relative=0.0,
    ),
    "cohesion": Parameter(
        "cohesion",
        "sand.cohesion",
        "Pa",
        1.0,
        Log(100.0),
        secant_absolute=20.0,
        secant_relative=0.1,
    ),
    "permeability": Parameter(
        "permeability",
        "sand.permeability",
        "m²",
        1.0,
        Log(1.0e-10),
        secant_absolute=0.0,
        secant_relative=0.1,
        porous=True,
    ),
}


def lookup(names) -> tuple[Parameter, ...]:
    """The Parameters named in ``names`` (a sequence or a comma-separated string); an unknown or
    repeated name is a ValueError that lists the known ones."""
    if isinstance(names, str):
        names = [n.strip() for n in names.split(",") if n.strip()]
    if not names:
        raise ValueError(f"no parameter named; choose from {sorted(PARAMETERS)}")
    unknown = [n for n in names if n not in PARAMETERS]
    if unknown:
        raise ValueError(f"unknown parameter(s) {unknown}; choose from {sorted(PARAMETERS)}")
    if len(set(names)) != len(names):
        raise ValueError(f"a parameter is named twice in {list(names)}")
    return tuple(PARAMETERS[n] for n in names)


def check_scene(parameters, scene) -> None:
    """A ValueError that says what to set when one of ``parameters`` does not act in ``scene``
    (permeability in a scene whose sand is not porous)."""
    for p in parameters:
        if p.porous and not scene.cfg.porous.enabled:
            raise ValueError(
                f"{p.name} acts only in porous sand, and the scene's sand is not porous; set "
                "[sand] porosity (e.g. 0.4) in the scene file"
            )


def apply(params: Params, parameters, values) -> Params:
    """``params`` with each of ``parameters`` set to the matching entry of ``values`` [P]."""
    for i, p in enumerate(parameters):
        params = p.set(params, values[i])
    return params
