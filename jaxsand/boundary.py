"""Domain walls: the faces of the box are solid, flat walls, made of mirror images of the fluid.

Every particle i closer than one support to a face sees, behind the face, the mirror images of
its own neighbors and of itself: the reflection R x_j across that face, and across two (three)
faces at once near an edge (a corner). The images take part in the SPH sums of i as if the
material went on behind the wall, mirrored (the ghost particles of Colagrossi & Landrini 2003):

  density (eq. 6)    ρ_i += Σ_j' m_j W̄(x_i − R x_j)                              (j = i included)
  pressure (eq. 4)   a_i += −Σ_j' m_j (p_i/ρ_i² + p_j'/ρ_j²) ∇W̄(x_i − R x_j)

An image carries its particle's pressure continued hydrostatically to where it sits,
p_j' = max(p_j + ρ_j g (z_j − z_j'), 0) (z up; the wall pressure of Adami et al. 2012), so that a
resting column is in equilibrium right down to the floor and the first layer of particles sits
half a spacing from it. Without gravity the mirrored system is the material doubled, and these
forces are the exact gradient of its Tait energy (the variational form of
``fluid.pressure_acceleration``): the walls conserve energy. An image j' can only be within the
support of i if j is (each reflected coordinate is farther from i than the original), so the
neighbor list of i holds every image i needs.

Wall viscosity treats the wall side as fixed layers of material at rest, summed in closed form
(``kernels.wall_tables``): Monaghan's artificial viscosity towards the face and a no-slip drag
along it. A particle that would still cross a face is put back on it and loses its outward normal
velocity.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import kernels, native
from .neighbors import FAR, pad, pair_sum
from .params import Config


class Images(NamedTuple):
    """The wall images of one step, one row per (particle, set of faces) with the particle within
    the largest support of each face in the set; M = Config.image_rows rows.

    row     [M]     int32, the particle (C on unused rows)
    flip    [M, d]  bool, the axes reflected (the nearest face of each)
    wall    [M, d]  the coordinate of the nearest face on each axis
    needed  []      int32, the rows this step needed (> M is an overflow)
    """

    row: jnp.ndarray
    flip: jnp.ndarray
    wall: jnp.ndarray
    needed: jnp.ndarray


def face_sets(dim: int) -> np.ndarray:
    """[S, d] bool: the non-empty sets of axes reflected at once (S = 3 in 2D, 7 in 3D)."""
    sets = [s for s in itertools.product((False, True), repeat=dim) if any(s)]
    return np.array(sets, dtype=bool)


def find_images(x: jnp.ndarray, alive: jnp.ndarray, h: jnp.ndarray, cfg: Config) -> Images:
    """The image rows of particles at x [C, d] (alive [C], supports h [C])."""
    x = jax.lax.stop_gradient(x)
    if native.applies(x, cfg):
        return Images(
            *native.find_images(x, alive, jax.lax.stop_gradient(h), cfg, face_sets(cfg.dim))
        )
    c = x.shape[0]
    lo = jnp.asarray(cfg.lower, x.dtype)
    hi = jnp.asarray(cfg.upper, x.dtype)
    d_lo, d_hi = x - lo, hi - x
    wall = jnp.where(d_lo <= d_hi, lo, hi)  # [C, d] the nearest face on each axis
    reach = jnp.max(jnp.where(alive, jax.lax.stop_gradient(h), 0.0))
    near = (jnp.minimum(d_lo, d_hi) < reach) & alive[:, None]  # [C, d]
    sets = face_sets(cfg.dim)
    wanted = jnp.all(jnp.where(sets[None], near[:, None, :], True), axis=-1)  # [C, S]
    flat = wanted.reshape(-1)
    n_sets = sets.shape[0]
    (sel,) = jnp.nonzero(flat, size=cfg.image_rows, fill_value=c * n_sets)
    row = (sel // n_sets).astype(jnp.int32)
    used = row < c
    flip = jnp.asarray(sets)[sel % n_sets] & used[:, None]
    return Images(
        row=row,
        flip=flip,
        wall=pad(wall, 0.0)[row],
        needed=jnp.sum(flat).astype(jnp.int32),
    )


def reflect(y: jnp.ndarray, flip: jnp.ndarray, wall: jnp.ndarray) -> jnp.ndarray:
    """R y: y [.., d] reflected across the faces at ``wall`` [.., d] on the axes ``flip``."""
    return jnp.where(flip, 2.0 * wall - y, y)


def _image_sum(term, images: Images, nbr, own, other, cfg: Config):
    """Σ over the rows of ``images`` of term(i, j') for j' the images of i and of its neighbors,
    added into the rows of the particles: own, other pytrees padded with ``pad`` ([C+1, ...]);
    ``term(o, t, flip, wall)`` gets row-aligned pytrees. Returns a pytree of [C, ...]."""
    rows = images.row
    own_r = jax.tree.map(lambda a: a[rows], own)
    self_r = jax.tree.map(lambda a: a[rows], other)
    nbr_r = pad(nbr, nbr.shape[0])[rows]  # [M, K]; the padding row is empty

    def fn(o, t):
        o, flip, wall = o
        return term(o, t, flip, wall)

    packed = (own_r, images.flip, images.wall)
    total = pair_sum(fn, nbr_r, packed, other, cfg.pair_loop)
    total = jax.tree.map(jnp.add, total, fn(packed, self_r))
    c = nbr.shape[0]
    return jax.tree.map(
        lambda a: jnp.zeros((c + 1,) + a.shape[1:], a.dtype).at[rows].add(a)[:c], total
    )


def _geometry(x_i, x_j, h_i, h_j, flip, wall, cfg: Config):
    """(x_i − R x_j, W̄, F̄) of a particle and an image, F̄ the gradient factor."""
    x_ij = x_i - reflect(x_j, flip, wall)
    r = jnp.sqrt(jnp.sum(x_ij * x_ij, axis=-1) + 1e-20)
    if cfg.uniform_support:
        w, f = kernels.w_and_grad_factor(r, cfg.support, cfg.dim)
    else:
        w, f = kernels.w_sym(r, h_i, h_j, cfg.dim), kernels.grad_w_sym_factor(r, h_i, h_j, cfg.dim)
    return x_ij, w, f


def image_density(x, h, mass, nbr, images: Images, cfg: Config) -> jnp.ndarray:
    """[C] the images' share of eq. (6), Σ_j' m_j W̄(x_i − R x_j). x [C, d]; h, mass [C]."""

    def term(o, t, flip, wall):
        x_ij, w, _ = _geometry(o[0], t[0], o[1], t[1], flip, wall, cfg)
        return t[2] * w

    own = (pad(x, FAR), pad(h, 1.0))
    other = (pad(x, FAR), pad(h, 1.0), pad(mass, 0.0))
    return _image_sum(term, images, nbr, own, other, cfg)


def image_pressure(p_j, rho_j, z_j, z_image, gravity):
    """Adami et al. 2012's wall pressure for an image: the pressure p_j of its particle continued
    hydrostatically from height z_j to the image's height z', max(p_j + ρ_j g (z_j − z'), 0)."""
    return jnp.maximum(p_j + rho_j * gravity * (z_j - z_image), 0.0)


def image_pressure_acceleration(x, h, rho, p, mass, nbr, images: Images, cfg: Config, gravity):
    """[C, d] the images' share of eq. (4), −Σ_j' m_j (p_i/ρ_i² + p_j'/ρ_j²) ∇W̄(x_i − R x_j),
    p_j' from ``image_pressure``; gravity g along −y (2D) or −z (3D). x [C, d]; h, rho, p, mass
    [C] (zero mass on the particles whose images do not count)."""
    up = cfg.dim - 1

    def term(o, t, flip, wall):
        x_i, h_i, pp_i = o
        x_j, h_j, m_j, rho_j, p_j = t
        x_ij, _, f = _geometry(x_i, x_j, h_i, h_j, flip, wall, cfg)
        z_image = reflect(x_j, flip, wall)[..., up]
        pp_j = image_pressure(p_j, rho_j, x_j[..., up], z_image, gravity) / rho_j**2
        return (-m_j * (pp_i + pp_j) * f)[..., None] * x_ij

    own = (pad(x, FAR), pad(h, 1.0), pad(p / rho**2, 0.0))
    other = (pad(x, FAR), pad(h, 1.0), pad(mass, 0.0), pad(rho, 1.0), pad(p, 0.0))
    return _image_sum(term, images, nbr, own, other, cfg)


def _tables(q: jnp.ndarray, cfg: Config) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(vn(q), vt(q)) of ``kernels.wall_tables``, interpolated linearly on its uniform grid of q
    and held at the end values beyond it (as ``jnp.interp``, without its search). q [any]."""
    qs, vn, vt = kernels.wall_tables(cfg.dim, round(cfg.spacing / cfg.support, 6))
    t = jnp.clip((q - qs[0]) / (qs[1] - qs[0]), 0.0, len(qs) - 1)
    i = jnp.minimum(jnp.floor(t).astype(jnp.int32), len(qs) - 2)
    frac = t - i
    out = []
    for table in (vn, vt):
        table = jnp.asarray(table, q.dtype)
        lo = table[i]
        out.append(lo + frac * (table[i + 1] - lo))
    return out[0], out[1]


def wall_viscous_acceleration(x, v, h, rho, rho0, alpha, sound_speed, cfg: Config):
    """[C, d] Monaghan's artificial viscosity between particles and the walls' layers (at rest):
    a_i = −Σ_layers m_j Π_ij ∇W_ij summed in closed form,
      normal:      −α c0 (ρ0/ρ̄)/(2 h_i) · vn(d/h_i) · u_n n    (u_n the speed towards the face)
      tangential:  −α c0 (ρ0/ρ̄)/(2 h_i) · vt(d/h_i) · v_t      (a no-slip drag)
    with ρ̄ = (ρ_i + ρ0)/2. x, v [C, d]; h, rho [C]; rho0 scalar or [C]."""
    lo = jnp.asarray(cfg.lower, x.dtype)
    hi = jnp.asarray(cfg.upper, x.dtype)
    d_lo, d_hi = x - lo, hi - x
    h_ = h[:, None]
    rho0_ = jnp.reshape(rho0, (-1, 1)) if jnp.ndim(rho0) else rho0
    coef = alpha * sound_speed * rho0_ / ((rho[:, None] + rho0_) * h_)
    (vn_lo, vt_lo), (vn_hi, vt_hi) = _tables(d_lo / h_, cfg), _tables(d_hi / h_, cfg)
    normal = jnp.minimum(v, 0.0) * vn_lo + jnp.maximum(v, 0.0) * vn_hi  # only towards a face
    vt_faces = vt_lo + vt_hi  # [C, d], per axis
    along = jnp.sum(vt_faces, axis=-1, keepdims=True) - vt_faces  # faces parallel to each axis
    return -coef * (normal + along * v)


def enforce_walls(x: jnp.ndarray, v: jnp.ndarray, cfg: Config):
    """Put particles that crossed a face back on it and remove their outward velocity.

    x, v [C, d] -> (x, v). A last resort: the images' pressure keeps particles away in normal flow.
    """
    lo = jnp.asarray(cfg.lower, x.dtype)
    hi = jnp.asarray(cfg.upper, x.dtype)
    below, above = x < lo, x > hi
    v = jnp.where(below, jnp.maximum(v, 0.0), jnp.where(above, jnp.minimum(v, 0.0), v))
    return jnp.clip(x, lo, hi), v
