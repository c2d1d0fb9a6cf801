"""Compiled pair loops for the CPU (``Config.pair_loop = "native"``).

The neighbor build and the two water pair passes (the density sum of eq. 6, and the accelerations
of eqs. 4–5 with artificial viscosity, surface tension and the walls' images) run as parallel
loops over particles compiled by numba, called from jitted code through ``jax.pure_callback``.
A loop reads each neighbor once, stops at the end of its list and is vectorised over the
neighbors, where XLA's CPU code for the same sums gathers every slot of every list.

Each pass computes the sums of its JAX counterpart term by term (the same kernels and the same
neighbors, in float32), and differentiates as that counterpart does: ``compiled`` wraps a pass in
a ``jax.custom_vjp`` whose backward pass is the vjp of the JAX code, so ``jax.grad`` through a
step gives the JAX step's gradient, and ``jax.vmap`` runs the loop once per batch member.
Forward-mode differentiation (``jax.jvp``) is not available through these passes.

The loops are written for three dimensions (2D arrays are padded with a zero third coordinate)
and in float32; float64 runs (``jax_enable_x64``) and runs on an accelerator take the JAX code
(``applies``).
"""

from __future__ import annotations

import functools
import threading

import jax
import jax.numpy as jnp
import numba
import numpy as np

from . import kernels
from .kernels import SIGMA

_LOCK = threading.Lock()  # numba's thread pool serves one caller at a time
# Reassociation lets a sum over neighbors be vectorised; no flag assumes finite values, so a NaN
# still propagates to the step's NaN check.
_JIT = dict(cache=True, error_model="numpy", fastmath={"reassoc", "contract", "nsz"})
_F = np.float32


# --------------------------------------------------------------------------------------------
# Inputs.


def applies(x, cfg) -> bool:
    """Whether the compiled loops serve arrays like x: Config.pair_loop is "native", x is float32
    (float64 runs, under ``jax_enable_x64``, take the JAX code) and JAX runs on the CPU (on an
    accelerator the JAX code runs where the arrays are)."""
    return cfg.pair_loop == "native" and x.dtype == _F and jax.default_backend() == "cpu"


def _as3(a: np.ndarray, fill=0) -> np.ndarray:
    """[C, d] -> [C, 3] (a 2D array gets a third column of ``fill``)."""
    a = np.asarray(a)
    if a.shape[1] == 3:
        return a
    return np.concatenate([a, np.full((a.shape[0], 3 - a.shape[1]), fill, a.dtype)], axis=1)


def kernel_constants(h: np.ndarray, cfg) -> np.ndarray:
    """[C, 3] float32 per particle: 1/h, σ_d/h^d and −20 σ_d/h^(d+2), the factors of
    ``kernels.w_and_grad_factor``; Config.support on every slot under uniform_support."""

    def factors(h):
        c_w = SIGMA[cfg.dim] / h**cfg.dim
        return np.stack([1.0 / h, c_w, -20.0 * c_w / h**2], axis=1).astype(_F)

    if cfg.uniform_support:  # one row, repeated
        return np.tile(factors(np.array([cfg.support], np.float64)), (len(h), 1))
    return factors(np.where(np.asarray(h) > 0, h, 1.0).astype(np.float64))


@numba.njit(inline="always")
def _wendland(r, inv_h, c_w, c_f):
    """(W(r, h), F) with ∇W = F x: the Wendland C2 kernel of ``kernels.w_and_grad_factor``, with
    the factors of ``kernel_constants``."""
    q = r * inv_h
    om = max(_F(1.0) - q, _F(0.0))
    om3 = om * om * om
    return c_w * om3 * om * (_F(1.0) + _F(4.0) * q), c_f * om3


@numba.njit(inline="always")
def _pair_kernel(r, kc, i, j, uniform):
    """(W̄, F̄, h̄) of a pair: the kernel of the one support under ``uniform``, else the
    shooting–gathering average of the two (``fluid.pair_geometry``). kc from
    ``kernel_constants``."""
    w_i, f_i = _wendland(r, kc[i, 0], kc[i, 1], kc[i, 2])
    if uniform:
        return w_i, f_i, _F(1.0) / kc[i, 0]
    w_j, f_j = _wendland(r, kc[j, 0], kc[j, 1], kc[j, 2])
    half = _F(0.5)
    return half * (w_i + w_j), half * (f_i + f_j), half * (_F(1.0) / kc[i, 0] + _F(1.0) / kc[j, 0])


@numba.njit(inline="always")
def _list_length(nbr, i, n):
    """The filled slots of row i of a neighbor list (empty slots, = n, come last)."""
    k = 0
    while k < nbr.shape[1] and nbr[i, k] < n:
        k += 1
    return k


@numba.njit(inline="always")
def _mirror(flip_m, wall_m, a):
    """(scale, offset) on axis a with (R y)_a = offset + scale · y_a (``boundary.reflect``)."""
    if flip_m[a]:
        return _F(-1.0), _F(2.0) * wall_m[a]
    return _F(1.0), _F(0.0)


@numba.njit(inline="always")
def _mirrors(flip_m, wall_m):
    """``_mirror`` on the three axes: (s0, o0, s1, o1, s2, o2)."""
    s0, o0 = _mirror(flip_m, wall_m, 0)
    s1, o1 = _mirror(flip_m, wall_m, 1)
    s2, o2 = _mirror(flip_m, wall_m, 2)
    return s0, o0, s1, o1, s2, o2


# --------------------------------------------------------------------------------------------
# Neighbor build (``neighbors.build``).


@numba.njit(parallel=True, **_JIT)
def _build(x, alive, lower, edge, shape, r2_max, k_cap, m_cap):
    """Cell list by a stable counting sort, then every alive pair closer than the search radius
    within the 27 cells around each particle. x [C, 3]; returns (nbr [C, K], max neighbors,
    max cell occupancy)."""
    n = x.shape[0]
    n_cells = shape[0] * shape[1] * shape[2]
    coords = np.empty((n, 3), np.int64)
    cid = np.empty(n, np.int64)
    for i in numba.prange(n):
        c = 0
        for a in range(3):
            k = min(max(int(np.floor((x[i, a] - lower[a]) / edge[a])), 0), shape[a] - 1)
            coords[i, a] = k
            c = c * shape[a] + k
        cid[i] = c if alive[i] else n_cells
    count = np.zeros(n_cells + 1, np.int64)
    for i in range(n):
        count[cid[i]] += 1
    start = np.zeros(n_cells + 1, np.int64)
    for c in range(1, n_cells + 1):
        start[c] = start[c - 1] + count[c - 1]
    fill = start.copy()
    order = np.empty(n, np.int64)
    for i in range(n):  # a stable counting sort: each cell's particles in slot order
        order[fill[cid[i]]] = i
        fill[cid[i]] += 1
    xs = np.empty((n, 3), x.dtype)  # positions in cell order: a cell's candidates are contiguous
    for t in numba.prange(n):
        xs[t] = x[order[t]]
    nbr = np.full((n, k_cap), n, np.int32)
    n_nb = np.zeros(n, np.int64)
    for u in numba.prange(start[n_cells]):  # the alive particles, in cell order
        i = order[u]
        found = 0
        for d0 in range(-1, 2):  # the cells around i, in the order of neighbors.build
            c0 = coords[i, 0] + d0
            for d1 in range(-1, 2):
                c1 = coords[i, 1] + d1
                for d2 in range(-1, 2):
                    c2 = coords[i, 2] + d2
                    if not (0 <= c0 < shape[0] and 0 <= c1 < shape[1] and 0 <= c2 < shape[2]):
                        continue
                    c = (c0 * shape[1] + c1) * shape[2] + c2
                    for t in range(start[c], start[c] + min(count[c], m_cap)):
                        dx0 = xs[u, 0] - xs[t, 0]
                        dx1 = xs[u, 1] - xs[t, 1]
                        dx2 = xs[u, 2] - xs[t, 2]
                        if t != u and dx0 * dx0 + dx1 * dx1 + dx2 * dx2 < r2_max:
                            if found < k_cap:
                                nbr[i, found] = order[t]
                            found += 1
        n_nb[i] = found
    return nbr, n_nb.max(), count[:n_cells].max()


def build(x, alive, cfg):
    """``neighbors.build`` as a compiled loop: (nbr [C, K] int32, max neighbors, max occupancy),
    the same lists in the same order."""
    pad3 = 3 - cfg.dim
    lower = np.array(list(cfg.lower) + [0.0] * pad3, _F)
    edge = (np.array(cfg.upper) - np.array(cfg.lower)) / np.array(cfg.grid_shape)
    edge = np.array(list(edge) + [1.0] * pad3, _F)
    shape = np.array(list(cfg.grid_shape) + [1] * pad3, np.int64)
    r2_max = _F(cfg.search_radius**2)

    def host(x, alive):
        with _LOCK:
            nbr, k, m = _build(
                _as3(x), np.asarray(alive), lower, edge, shape, r2_max,
                cfg.neighbor_capacity, cfg.cell_capacity,
            )  # fmt: skip
        return nbr, np.int32(k), np.int32(m)

    out = (
        jax.ShapeDtypeStruct((x.shape[0], cfg.neighbor_capacity), jnp.int32),
        jax.ShapeDtypeStruct((), jnp.int32),
        jax.ShapeDtypeStruct((), jnp.int32),
    )
    return jax.pure_callback(host, out, x, alive, vmap_method="sequential")


# --------------------------------------------------------------------------------------------
# Wall images (``boundary.find_images``).


@numba.njit(**_JIT)
def _find_images(x, alive, h, lower, upper, sets, rows):
    """One row per (particle, set of faces) with the particle within the largest support of every
    face of the set, in (particle, set) order. x [C, d]; returns (row, flip, wall, needed)."""
    n, dim = x.shape
    reach = _F(0.0)
    for i in range(n):
        if alive[i]:
            reach = max(reach, h[i])
    row = np.full(rows, n, np.int32)
    flip = np.zeros((rows, dim), np.bool_)
    wall = np.zeros((rows, dim), _F)
    near = np.empty(dim, np.bool_)
    nearest = np.empty(dim, _F)
    needed = 0
    for i in range(n):
        if not alive[i]:
            continue
        for a in range(dim):
            d_lo, d_hi = x[i, a] - lower[a], upper[a] - x[i, a]
            nearest[a] = lower[a] if d_lo <= d_hi else upper[a]
            near[a] = min(d_lo, d_hi) < reach
        for s in range(sets.shape[0]):
            wanted = True
            for a in range(dim):
                wanted = wanted and (near[a] or not sets[s, a])
            if not wanted:
                continue
            if needed < rows:
                row[needed] = i
                for a in range(dim):
                    flip[needed, a] = sets[s, a]
                    wall[needed, a] = nearest[a]
            needed += 1
    return row, flip, wall, needed


def find_images(x, alive, h, cfg, sets: np.ndarray):
    """``boundary.find_images`` as a compiled loop: the same rows in the same order,
    (row [M], flip [M, d], wall [M, d], needed []); ``sets`` from ``boundary.face_sets``."""
    lower, upper = np.asarray(cfg.lower, _F), np.asarray(cfg.upper, _F)
    rows = cfg.image_rows

    def host(x, alive, h):
        with _LOCK:
            row, flip, wall, needed = _find_images(
                np.asarray(x), np.asarray(alive), np.asarray(h), lower, upper, sets, rows
            )
        return row, flip, wall, np.int32(needed)

    out = (
        jax.ShapeDtypeStruct((rows,), jnp.int32),
        jax.ShapeDtypeStruct((rows, cfg.dim), jnp.bool_),
        jax.ShapeDtypeStruct((rows, cfg.dim), x.dtype),
        jax.ShapeDtypeStruct((), jnp.int32),
    )
    return jax.pure_callback(host, out, x, alive, h, vmap_method="sequential")


# --------------------------------------------------------------------------------------------
# Density, eq. (6) (``fluid.density_sum``).


@numba.njit(parallel=True, **_JIT)
def _density(x, mass, kc, nbr, row, flip, wall, uniform):
    """Eq. (6) per particle over its list and itself, then the wall images row by row. [C]"""
    n = x.shape[0]
    rho = np.empty(n, _F)
    for i in numba.prange(n):
        total = _F(0.0)
        for k in range(_list_length(nbr, i, n)):
            j = nbr[i, k]
            dx0 = x[i, 0] - x[j, 0]
            dx1 = x[i, 1] - x[j, 1]
            dx2 = x[i, 2] - x[j, 2]
            r = np.sqrt(dx0 * dx0 + dx1 * dx1 + dx2 * dx2 + _F(1e-20))
            w, _, _ = _pair_kernel(r, kc, i, j, uniform)
            total += mass[j] * w
        w_self, _, _ = _pair_kernel(_F(0.0), kc, i, i, uniform)
        rho[i] = total + mass[i] * w_self  # in the order of fluid.density_sum
    per_row = np.zeros(row.shape[0], _F)
    for m in numba.prange(row.shape[0]):
        i = row[m]
        if i >= n:
            continue
        s0, o0, s1, o1, s2, o2 = _mirrors(flip[m], wall[m])
        total = _F(0.0)
        for k in range(-1, _list_length(nbr, i, n)):
            j = i if k < 0 else nbr[i, k]
            dx0 = x[i, 0] - (o0 + s0 * x[j, 0])
            dx1 = x[i, 1] - (o1 + s1 * x[j, 1])
            dx2 = x[i, 2] - (o2 + s2 * x[j, 2])
            r = np.sqrt(dx0 * dx0 + dx1 * dx1 + dx2 * dx2 + _F(1e-20))
            w, _, _ = _pair_kernel(r, kc, i, j, uniform)
            total += mass[j] * w
        per_row[m] = total
    for m in range(row.shape[0]):
        if row[m] < n:
            rho[row[m]] += per_row[m]
    return rho


def density(x, h, mass, nbr, images, cfg):
    """The density sum of ``fluid.density_sum`` as a compiled loop. [C]"""

    def host(x, h, mass, nbr, row, flip, wall):
        with _LOCK:
            return _density(
                _as3(x), np.asarray(mass), kernel_constants(h, cfg), np.asarray(nbr),
                np.asarray(row), _as3(flip, False), _as3(wall), cfg.uniform_support,
            )  # fmt: skip

    out = jax.ShapeDtypeStruct(mass.shape, mass.dtype)
    return jax.pure_callback(
        host, out, x, h, mass, nbr, images.row, images.flip, images.wall, vmap_method="sequential"
    )


# --------------------------------------------------------------------------------------------
# Water accelerations, eqs. (4)–(5) (``fluid.pair_water_acceleration``).


@numba.njit(parallel=True, **_JIT)
def _acceleration(
    x, v, h, rho, p, mass, kc, nbr, row, flip, wall, coef, lower, upper, tables, dim, uniform
):
    """Eqs. (4)–(5), artificial viscosity and surface tension over each list, the images' pressure
    row by row, and the walls' viscosity per particle. x, v [C, 3]; returns [C, 3]."""
    mu, alpha, c0, kappa, m_ref, gravity = coef[0], coef[1], coef[2], coef[3], coef[4], coef[5]
    n = x.shape[0]
    up = dim - 1
    zero, half, two = _F(0.0), _F(0.5), _F(2.0)
    inv_rho = np.empty(n, _F)
    pp = np.empty(n, _F)
    for i in numba.prange(n):
        inv_rho[i] = _F(1.0) / rho[i]
        pp[i] = p[i] * inv_rho[i] * inv_rho[i]
    acc = np.zeros((n, 3), _F)
    for i in numba.prange(n):
        a0 = a1 = a2 = zero
        for k in range(_list_length(nbr, i, n)):
            j = nbr[i, k]
            dx0 = x[i, 0] - x[j, 0]
            dx1 = x[i, 1] - x[j, 1]
            dx2 = x[i, 2] - x[j, 2]
            dv0 = v[i, 0] - v[j, 0]
            dv1 = v[i, 1] - v[j, 1]
            dv2 = v[i, 2] - v[j, 2]
            r2 = dx0 * dx0 + dx1 * dx1 + dx2 * dx2
            vx = dv0 * dx0 + dv1 * dx1 + dv2 * dx2
            w, f, h_ij = _pair_kernel(np.sqrt(r2 + _F(1e-20)), kc, i, j, uniform)
            hs = half * h_ij
            inv_r2 = _F(1.0) / (r2 + _F(kernels.ETA2) * hs * hs)
            pi_ij = -alpha * c0 * hs * min(vx, zero) * inv_r2 * half * (inv_rho[i] + inv_rho[j])
            cx = (
                -mass[j] * (pp[i] + pp[j]) * f  # eq. (4)
                - mass[j] * pi_ij * f  # artificial viscosity (Monaghan 1992)
                - kappa * (mass[j] / m_ref) * w  # surface tension (Becker & Teschner 2007)
            )
            cv = two * mu * mass[j] * inv_rho[i] * inv_rho[j] * f * r2 * inv_r2  # eq. (5)
            a0 += cx * dx0 + cv * dv0
            a1 += cx * dx1 + cv * dv1
            a2 += cx * dx2 + cv * dv2
        acc[i, 0], acc[i, 1], acc[i, 2] = a0, a1, a2
    per_row = np.zeros((row.shape[0], 3), _F)
    for m in numba.prange(row.shape[0]):  # the images' pressure (boundary.py)
        i = row[m]
        if i >= n:
            continue
        s0, o0, s1, o1, s2, o2 = _mirrors(flip[m], wall[m])
        a0 = a1 = a2 = zero
        for k in range(-1, _list_length(nbr, i, n)):
            j = i if k < 0 else nbr[i, k]
            dx0 = x[i, 0] - (o0 + s0 * x[j, 0])
            dx1 = x[i, 1] - (o1 + s1 * x[j, 1])
            dx2 = x[i, 2] - (o2 + s2 * x[j, 2])
            _, f, _ = _pair_kernel(
                np.sqrt(dx0 * dx0 + dx1 * dx1 + dx2 * dx2 + _F(1e-20)), kc, i, j, uniform
            )
            z_image = (o1 + s1 * x[j, 1]) if up == 1 else (o2 + s2 * x[j, 2])
            p_image = max(p[j] + rho[j] * gravity * (x[j, up] - z_image), zero)  # Adami et al.
            c = -mass[j] * (pp[i] + p_image * inv_rho[j] * inv_rho[j]) * f
            a0 += c * dx0
            a1 += c * dx1
            a2 += c * dx2
        per_row[m, 0], per_row[m, 1], per_row[m, 2] = a0, a1, a2
    for m in range(row.shape[0]):
        if row[m] < n:
            for a in range(3):
                acc[row[m], a] += per_row[m, a]
    rho0 = coef[6]
    for i in numba.prange(n):  # the walls' viscosity (boundary.wall_viscous_acceleration)
        inv_h = _F(1.0) / h[i]
        c = alpha * c0 * rho0 / ((rho[i] + rho0) * h[i])
        vt_sum = _F(0.0)
        for a in range(dim):
            vt_sum += _wall_table((x[i, a] - lower[a]) * inv_h, tables)[1]
            vt_sum += _wall_table((upper[a] - x[i, a]) * inv_h, tables)[1]
        for a in range(dim):
            vn_lo, vt_lo = _wall_table((x[i, a] - lower[a]) * inv_h, tables)
            vn_hi, vt_hi = _wall_table((upper[a] - x[i, a]) * inv_h, tables)
            normal = min(v[i, a], zero) * vn_lo + max(v[i, a], zero) * vn_hi  # towards a face
            along = vt_sum - vt_lo - vt_hi  # the faces parallel to axis a
            acc[i, a] -= c * (normal + along * v[i, a])
    return acc


@numba.njit(inline="always")
def _wall_table(q, tables):
    """(vn(q), vt(q)) of ``kernels.wall_tables`` as ``boundary._tables`` interpolates them;
    tables [3, n]: the grid of q, vn, vt."""
    qs = tables[0]
    last = qs.shape[0] - 1
    t = min(max((q - qs[0]) / (qs[1] - qs[0]), _F(0.0)), _F(last))
    k = min(int(np.floor(t)), last - 1)
    frac = t - _F(k)
    vn = tables[1, k] + frac * (tables[1, k + 1] - tables[1, k])
    vt = tables[2, k] + frac * (tables[2, k + 1] - tables[2, k])
    return vn, vt


def acceleration(x, v, h, rho, p, mass, params, nbr, images, cfg):
    """The accelerations of ``fluid.water_acceleration_terms`` as a compiled loop. [C, d]"""
    coef = jnp.stack(
        [
            params.viscosity,
            params.artificial_viscosity,
            params.sound_speed,
            params.surface_tension,
            params.water_density * cfg.spacing**cfg.dim,
            params.gravity,
            params.water_density,
        ]
    ).astype(jnp.float32)
    lower, upper = np.asarray(cfg.lower, _F), np.asarray(cfg.upper, _F)
    tables = np.stack(kernels.wall_tables(cfg.dim, round(cfg.spacing / cfg.support, 6))).astype(_F)

    def host(x, v, h, rho, p, mass, nbr, row, flip, wall, coef):
        with _LOCK:
            acc = _acceleration(
                _as3(x), _as3(v), np.asarray(h), np.asarray(rho), np.asarray(p),
                np.asarray(mass), kernel_constants(h, cfg), np.asarray(nbr), np.asarray(row),
                _as3(flip, False), _as3(wall), np.asarray(coef), lower, upper, tables, cfg.dim,
                cfg.uniform_support,
            )  # fmt: skip
        return acc[:, : cfg.dim]

    out = jax.ShapeDtypeStruct(x.shape, x.dtype)
    return jax.pure_callback(
        host,
        out,
        x, v, h, rho, p, mass, nbr, images.row, images.flip, images.wall, coef,
        vmap_method="sequential",
    )  # fmt: skip


# --------------------------------------------------------------------------------------------
# Differentiation.


def compiled(reference, forward, n_diff: int):
    """``forward`` (a compiled pass) with the gradient of ``reference`` (its JAX counterpart).

    Both are called as f(*args, cfg): the first ``n_diff`` args are differentiable pytrees of
    float arrays, the others (neighbor lists, wall images) are not, and the static Config comes
    last. Returns f(*args, cfg) whose value is ``forward``'s and whose vjp is ``reference``'s;
    where the loops do not apply (``applies``: another pair loop, float64, an accelerator) it is
    ``reference`` itself.
    """

    @functools.cache
    def with_reference_vjp(n_args: int):
        f = jax.custom_vjp(forward, nondiff_argnums=(n_args - 1,))

        def fwd(*args):
            return forward(*args), args[:-1]

        def bwd(cfg, args, cotangent):
            diff, rest = args[:n_diff], args[n_diff:]
            _, vjp = jax.vjp(lambda *d: reference(*d, *rest, cfg), *diff)
            return (*vjp(cotangent), *[None] * len(rest))

        f.defvjp(fwd, bwd)
        return f

    def call(*args):
        if not applies(jax.tree.leaves(args[0])[0], args[-1]):
            return reference(*args)
        return with_reference_vjp(len(args))(*args)

    return call
