"""Params (traced, differentiable) and Config (static, hashable).

Params holds every physical constant a user may fit; its leaves are traced arrays, so ``jax.grad``,
``jax.vmap`` and ``jax.jit`` apply to all of them and changing a value never recompiles.
Config holds sizes, switches and the time step: changing it recompiles.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp


class Params(NamedTuple):
    """Physical constants, SI units. Every leaf is a scalar array.

    gravity               magnitude of g, along −y (2D) or −z (3D)              [m/s²]
    water_density         rest density ρ0 of water                               [kg/m³]
    viscosity             dynamic viscosity μ of water (thesis eq. 5)            [Pa·s]
    artificial_viscosity  Monaghan's α, the WCSPH stabiliser (dimensionless)
    surface_tension       Becker & Teschner 2007 cohesion constant κ             [m^d/s²]
    sound_speed           numerical speed of sound c0 of the Tait law (eq. 7)    [m/s]
    damping               linear velocity damping ζ, a = −ζ v, for settling runs [1/s]
    sand_density          rest density of the sand continuum ρ_s0               [kg/m³]
    friction_angle        internal friction angle φ of sand (radians)           (eqs. 8, 10)
    cohesion              Mohr–Coulomb cohesion c of dry sand                   [Pa] (eq. 10)
    yield_temperature     width of the smooth relaxation of the yield switch   [Pa]
                          (used only where Config.smooth_yield is on)
    """

    gravity: jnp.ndarray
    water_density: jnp.ndarray
    viscosity: jnp.ndarray
    artificial_viscosity: jnp.ndarray
    surface_tension: jnp.ndarray
    sound_speed: jnp.ndarray
    damping: jnp.ndarray
    sand_density: jnp.ndarray
    friction_angle: jnp.ndarray
    cohesion: jnp.ndarray
    yield_temperature: jnp.ndarray


def make_params(**values: float) -> Params:
    """Params from keyword values (float32 scalars); missing keys take water defaults."""
    defaults = dict(
        gravity=9.81,
        water_density=1000.0,
        viscosity=1.0e-3,
        artificial_viscosity=0.05,
        surface_tension=0.0,
        sound_speed=30.0,
        damping=0.0,
        sand_density=1600.0,
        friction_angle=0.5235987755982988,
        cohesion=0.0,
        yield_temperature=1.0,
    )
    unknown = set(values) - set(defaults)
    if unknown:
        raise TypeError(f"unknown Params fields {sorted(unknown)}; known: {sorted(defaults)}")
    defaults.update(values)
    return Params(**{k: jnp.asarray(defaults[k], dtype=jnp.float32) for k in Params._fields})


PAIR_LOOPS = ("native", "scan", "dense")


@dataclasses.dataclass(frozen=True)
class Config:
    """Static description of a simulation: sizes, box, time step, switches.

    dim                2 or 3
    capacity           C, the number of particle slots (alive + free pool)
    spacing            initial particle spacing Δx [m]
    support            kernel support radius h of a particle at the initial spacing [m]
    dt                 fixed time step [s]
    lower, upper       the domain box [m]; its faces are solid walls
    neighbor_capacity  K, neighbor slots per particle (search radius = largest h + skin)
    cell_capacity      particles one cell of the search grid may hold
    skin               Verlet skin [m]: lists are rebuilt once a particle moved more than skin/2
    gamma              Tait exponent (eq. 7)
    pair_loop          how the water pair sums and the neighbor build run: "native" (compiled
                       parallel loops on the CPU, ``native.py``; the JAX code's gradient; float64
                       and accelerator runs take "scan"), or in JAX:
                       "scan" (a loop over neighbor slots) or "dense" (one [C, K] gather).
                       Sand's pair terms are JAX code under each; "native" runs them as "scan"
    smooth_yield       relax the Mohr–Coulomb switch into a sigmoid (for gradients w.r.t. c, φ)
    wall_capacity      rows of wall images (``boundary.find_images``): one per particle near a
                       face, edge or corner; None allows every particle S of them (S = 3 in 2D,
                       7 in 3D)
    uniform_support    every particle has the support ``support`` (no adaptive sampling): pair
                       terms then use one kernel of that constant radius, which equals the
                       shooting–gathering average and costs half as much
    sand               the state may hold sand; False leaves the sand stage out of the compiled
                       step (no process turns water into sand, so a scene without sand bodies
                       never needs it)
    """

    dim: int
    capacity: int
    spacing: float
    support: float
    dt: float
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    neighbor_capacity: int = 64
    cell_capacity: int = 32
    skin: float = 0.0
    gamma: float = 7.0
    pair_loop: str = "native"
    smooth_yield: bool = False
    uniform_support: bool = True
    wall_capacity: int | None = None
    sand: bool = True

    def __post_init__(self):
        if self.dim not in (2, 3):
            raise ValueError(f"Config.dim must be 2 or 3, got {self.dim}")
        if len(self.lower) != self.dim or len(self.upper) != self.dim:
            raise ValueError("Config.lower and Config.upper need one entry per dimension")
        if self.pair_loop not in PAIR_LOOPS:
            raise ValueError(
                f"Config.pair_loop must be one of {PAIR_LOOPS}, got {self.pair_loop!r}"
            )

    @property
    def search_radius(self) -> float:
        """Neighbor search radius: the largest support plus the Verlet skin."""
        return self.support + self.skin

    @property
    def image_rows(self) -> int:
        """Rows of wall images: ``wall_capacity``, or (2^d − 1) per particle slot."""
        if self.wall_capacity is not None:
            return self.wall_capacity
        return (2**self.dim - 1) * self.capacity

    @property
    def grid_shape(self) -> tuple[int, ...]:
        """Cells of the search grid per axis (cell edge >= search radius)."""
        r = self.search_radius
        return tuple(
            max(1, int((u - l) // r)) for l, u in zip(self.lower, self.upper, strict=False)
        )

    def replace(self, **changes) -> Config:
        return dataclasses.replace(self, **changes)
