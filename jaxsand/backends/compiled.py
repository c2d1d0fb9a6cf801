"""Compiled pair loops for the CPU (Config.backend = "numba"): the only module that imports numba.

The loops are generic: a loop over each particle's neighbor list and a loop over the rows of wall
images, each in a scalar, a vector and a tensor form (a term of the component form that gives
WIDTH scalars, ``jaxsand.sph.pairs``), and a loop over particles and axes for the walls'
viscosity. They gather the pair geometry (x_ij, r², v_ij·x_ij, the kernel of
``kernels.pair_kernel``, the mirror images of ``pairs.reflect``), call a *term* (a pair formula of
the index form, ``jaxsand.sph.pairs``) and accumulate; a pass specialises them to its terms
(``Term``). No physics is written here: every formula a loop calls is the registered function of
its module (``jaxsand.core.formula``), compiled with the vocabulary rebound to scalars.

The loops run in parallel over the wanted particles (``PassLists.rows``, shared out evenly by
numba's prange; the other rows are zero), read each neighbor once, stop at the end of a list and
are vectorised over the neighbors; they are written for three dimensions (2D
arrays are padded with a zero third coordinate) and in float32. The neighbor build and the
search for wall images are compiled here too. Compiled code is cached on disk under a name that
carries a hash of the formulas' sources, so that an edited formula is compiled again.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import threading
import types

import jax
import jax.numpy as jnp
import numba
import numpy as np

from ..core.formula import FORMULAS

_LOCK = threading.Lock()  # numba's thread pool serves one caller at a time
# Reassociation lets a sum over neighbors be vectorised; no flag assumes finite values, so a NaN
# still propagates to the step's NaN check.
_JIT = dict(cache=True, error_model="numpy", fastmath={"reassoc", "contract", "nsz"})
_F = np.float32


# --------------------------------------------------------------------------------------------
# The formulas, compiled.


@numba.njit(inline="always")
def _floor_index(t):
    return int(np.floor(t))


@numba.njit(inline="always")
def _max(a, b):
    return a if a > b else b  # a select, which vectorises (the builtin max branches on NaN)


@numba.njit(inline="always")
def _min(a, b):
    return a if a < b else b


_VOCABULARY = {
    "sqrt": np.sqrt,
    "maximum": _max,
    "minimum": _min,
    "F": np.float32,
    "floor_index": _floor_index,
}


@functools.cache
def _formulas() -> tuple[dict, str]:
    """({name: compiled formula}, hash of their sources): every registered formula cloned with
    the vocabulary rebound to scalars and the other formulas to their compiled clones; they are
    also made globals of this module, where the gather helpers of the templates call them."""
    namespaces: dict[str, dict] = {}
    compiled: dict[str, object] = {}
    for name, fn in FORMULAS.items():
        ns = namespaces.setdefault(fn.__module__, {**fn.__globals__, **_VOCABULARY})
        clone = types.FunctionType(fn.__code__, ns, name, fn.__defaults__, fn.__closure__)
        compiled[name] = numba.njit(inline="always")(clone)
    for ns in namespaces.values():
        ns.update(compiled)
    globals().update(compiled)
    sources = "".join(inspect.getsource(FORMULAS[n]) for n in sorted(FORMULAS))
    return compiled, hashlib.sha256(sources.encode()).hexdigest()[:12]


@functools.cache
def _tuple_sum(width: int):
    """add(a, b) -> the componentwise sum of two tuples of ``width`` scalars, written out so that
    a loop keeps a tensor term's running sum in registers."""
    items = ", ".join(f"a[{k}] + b[{k}]" for k in range(width))
    ns: dict = {}
    exec(f"def add(a, b):\n    return ({items},)\n", ns)
    return numba.njit(inline="always")(ns["add"])


@functools.cache
def specialise(template, term, uniform: bool, vector: bool = False, width: int = 0):
    """``template`` compiled with ``term`` (a registered formula) as its term, and UNIFORM
    (Config.uniform_support), VECTOR (a vector term) and WIDTH (the components of a tensor term)
    as constants: a parallel loop cached on disk under the names of both and the hash of the
    formulas."""
    compiled, digest = _formulas()
    ns = {**template.__globals__, **compiled, "term": compiled[term.__name__]}
    ns.update(UNIFORM=uniform, VECTOR=vector, WIDTH=width, ZERO=(_F(0.0),) * width)
    ns.update(add=_tuple_sum(width) if width else None)
    fn = types.FunctionType(template.__code__, ns, template.__name__)
    kind = ("uniform" if uniform else "mixed") + ("_vector" if vector else "")
    kind += f"_width{width}" if width else ""
    fn.__qualname__ = f"{template.__name__}_{term.__name__}_{kind}_{digest}"
    return numba.njit(parallel=True, **_JIT)(fn)


# --------------------------------------------------------------------------------------------
# Inputs.


def as3(a, fill=0) -> np.ndarray:
    """[C, d] -> [C, 3] (a 2D array gets a third column of ``fill``)."""
    a = np.asarray(a)
    if a.shape[1] == 3:
        return a
    return np.concatenate([a, np.full((a.shape[0], 3 - a.shape[1]), fill, a.dtype)], axis=1)


# --------------------------------------------------------------------------------------------
# Loop templates: ``term`` and the formulas are bound by ``specialise``.


@numba.njit(inline="always")
def _list_length(nbr, i, n):
    """The filled slots of row i of a neighbor list (empty slots, = n, come last)."""
    k = 0
    while k < nbr.shape[1] and nbr[i, k] < n:
        k += 1
    return k


@numba.njit(inline="always")
def _kernel(r, kc, i, j, uniform):
    """(W̄, F̄, h̄) of ``pair_kernel`` with the factors kc [C, 3] of i and j (of i alone under
    a uniform support, so that the loop reads nothing more of j)."""
    if uniform:
        return pair_kernel(r, kc[i, 0], kc[i, 1], kc[i, 2], kc[i, 0], kc[i, 1], kc[i, 2], True)
    return pair_kernel(r, kc[i, 0], kc[i, 1], kc[i, 2], kc[j, 0], kc[j, 1], kc[j, 2], False)


@numba.njit(inline="always")
def _pair(x, v, kc, i, j, uniform):
    """The geometry of neighbor j of i: x_ij (3), v_ij (3), r², v_ij·x_ij, W̄, F̄, h̄."""
    dx0, dx1, dx2 = x[i, 0] - x[j, 0], x[i, 1] - x[j, 1], x[i, 2] - x[j, 2]
    dv0, dv1, dv2 = v[i, 0] - v[j, 0], v[i, 1] - v[j, 1], v[i, 2] - v[j, 2]
    r2 = dx0 * dx0 + dx1 * dx1 + dx2 * dx2
    w, f, hbar = _kernel(pair_distance(r2), kc, i, j, uniform)
    return dx0, dx1, dx2, dv0, dv1, dv2, r2, dv0 * dx0 + dv1 * dx1 + dv2 * dx2, w, f, hbar


@numba.njit(inline="always")
def _image(x, kc, flip, wall, m, i, j, uniform, up):
    """The geometry of the image R x_j of j across the faces of image row m, seen from i:
    x_i − R x_j (3), r², W̄, F̄, h̄, and the vertical coordinates of j and of its image."""
    y0 = reflect(x[j, 0], flip[m, 0], wall[m, 0])
    y1 = reflect(x[j, 1], flip[m, 1], wall[m, 1])
    y2 = reflect(x[j, 2], flip[m, 2], wall[m, 2])
    dx0, dx1, dx2 = x[i, 0] - y0, x[i, 1] - y1, x[i, 2] - y2
    r2 = dx0 * dx0 + dx1 * dx1 + dx2 * dx2
    w, f, hbar = _kernel(pair_distance(r2), kc, i, j, uniform)
    return dx0, dx1, dx2, r2, w, f, hbar, x[j, up], y1 if up == 1 else y2


@numba.njit(inline="always")
def _scatter(out, row, per_row):
    """out[row[m], a] += per_row[m, a] for the used image rows, in row order. [C, A]"""
    for m in range(row.shape[0]):
        if row[m] < out.shape[0]:
            for a in range(out.shape[1]):
                out[row[m], a] += per_row[m, a]
    return out


def neighbor_scalar_sum(x, v, kc, nbr, rows, side, coef, include_self):
    """[C] Σ_j term(i, j, r2, vx, w, f, hbar, side, coef) over the list of each particle i of
    ``rows`` (and j = i at r = 0); zero on the other rows."""
    n = x.shape[0]
    out = np.zeros(n, _F)
    for t in numba.prange(rows.shape[0]):
        i = rows[t]
        total = _F(0.0)
        for k in range(_list_length(nbr, i, n)):
            j = nbr[i, k]
            _, _, _, _, _, _, r2, vx, w, f, hbar = _pair(x, v, kc, i, j, UNIFORM)
            total += term(i, j, r2, vx, w, f, hbar, side, coef)
        if include_self:
            w, f, hbar = _kernel(_F(0.0), kc, i, i, UNIFORM)
            total += term(i, i, _F(0.0), _F(0.0), w, f, hbar, side, coef)
        out[i] = total
    return out


def neighbor_vector_sum(x, v, kc, nbr, rows, side, coef, include_self):
    """[C, 3] Σ_j (x_ij c_x + v_ij c_v), (c_x, c_v) = term(i, j, r2, vx, w, f, hbar, side,
    coef), over each list (``include_self`` is not used: the pair vectors vanish at j = i)."""
    n = x.shape[0]
    out = np.zeros((n, 3), _F)
    for t in numba.prange(rows.shape[0]):
        i = rows[t]
        a0 = a1 = a2 = _F(0.0)
        for k in range(_list_length(nbr, i, n)):
            j = nbr[i, k]
            dx0, dx1, dx2, dv0, dv1, dv2, r2, vx, w, f, hbar = _pair(x, v, kc, i, j, UNIFORM)
            cx, cv = term(i, j, r2, vx, w, f, hbar, side, coef)
            a0 += cx * dx0 + cv * dv0
            a1 += cx * dx1 + cv * dv1
            a2 += cx * dx2 + cv * dv2
        out[i, 0], out[i, 1], out[i, 2] = a0, a1, a2
    return out


def image_sum(x, kc, nbr, wanted, row, flip, wall, side, coef, up):
    """[C, 1] Σ over the image rows m of c = term(i, j', r2, w, f, hbar, z_j, z_j', side, coef)
    for j' the reflections (``reflect``, across the faces of row m) of i and of its neighbors j;
    [C, 3] Σ x_ij' c under VECTOR; the rows of particles not ``wanted`` are left out."""
    n = x.shape[0]
    width = 3 if VECTOR else 1
    per_row = np.zeros((row.shape[0], width), _F)
    for m in numba.prange(row.shape[0]):
        i = row[m]
        if i >= n or not wanted[i]:
            continue
        a0 = a1 = a2 = _F(0.0)
        for k in range(-1, _list_length(nbr, i, n)):
            j = i if k < 0 else nbr[i, k]
            dx0, dx1, dx2, r2, w, f, hbar, z_j, z_im = _image(
                x, kc, flip, wall, m, i, j, UNIFORM, up
            )
            c = term(i, j, r2, w, f, hbar, z_j, z_im, side, coef)
            if VECTOR:
                a0 += c * dx0
                a1 += c * dx1
                a2 += c * dx2
            else:
                a0 += c
        per_row[m, 0] = a0
        if VECTOR:
            per_row[m, 1], per_row[m, 2] = a1, a2
    return _scatter(np.zeros((n, width), _F), row, per_row)


def neighbor_tensor_sum(x, kc, nbr, rows, side, coef):
    """[C, WIDTH] Σ_j term(i, j, x_ij (3), r2, w, f, hbar, side, coef), a tensor term's WIDTH
    components, over each list (the pair vectors of the component form vanish at j = i)."""
    n = x.shape[0]
    out = np.zeros((n, WIDTH), _F)
    for t in numba.prange(rows.shape[0]):
        i = rows[t]
        total = ZERO
        for k in range(_list_length(nbr, i, n)):
            j = nbr[i, k]
            dx0, dx1, dx2, _, _, _, r2, _, w, f, hbar = _pair(x, x, kc, i, j, UNIFORM)
            total = add(total, term(i, j, dx0, dx1, dx2, r2, w, f, hbar, side, coef))
        for a in range(WIDTH):
            out[i, a] = total[a]
    return out


def image_tensor_sum(x, kc, nbr, wanted, row, flip, wall, side, coef, up):
    """[C, WIDTH] Σ over the image rows m of term(i, j', x_ij' (3), r2, w, f, hbar, z_j, z_j',
    flip_m (3), side, coef) for j' the reflections of i and of its neighbors j (``image_sum``)."""
    n = x.shape[0]
    per_row = np.zeros((row.shape[0], WIDTH), _F)
    for m in numba.prange(row.shape[0]):
        i = row[m]
        if i >= n or not wanted[i]:
            continue
        total = ZERO
        for k in range(-1, _list_length(nbr, i, n)):
            j = i if k < 0 else nbr[i, k]
            dx0, dx1, dx2, r2, w, f, hbar, z_j, z_im = _image(
                x, kc, flip, wall, m, i, j, UNIFORM, up
            )
            t = term(i, j, dx0, dx1, dx2, r2, w, f, hbar, z_j, z_im,
                     flip[m, 0], flip[m, 1], flip[m, 2], side, coef)  # fmt: skip
            total = add(total, t)
        for a in range(WIDTH):
            per_row[m, a] = total[a]
    return _scatter(np.zeros((n, WIDTH), _F), row, per_row)


def wall_sum(x, v, rows, side, coef, walls, dim):
    """[C, 3] term(i, a, x, v, side, coef, walls) for every particle i and axis a < dim."""
    n = x.shape[0]
    out = np.zeros((n, 3), _F)
    for t in numba.prange(rows.shape[0]):
        i = rows[t]
        for a in range(dim):
            out[i, a] = term(i, a, x, v, side, coef, walls)
    return out


def run_terms(terms, inputs, lists, kc, cfg, vector: bool):
    """Σ of the ``terms`` (``jaxsand.backends.Term``) by the compiled loops, called from jitted
    code through ``jax.pure_callback``: [C], with ``vector`` [C, d], of tensor terms [C, width].
    inputs, lists: the PassInputs and PassLists of ``jaxsand.sph.pairs.pair_pass``; kc [C, 3] the
    kernel factors (h, c_w, c_f) of every particle."""
    dim, uniform, up = cfg.dim, cfg.uniform_support, cfg.dim - 1
    width = terms[0].width
    loops = []
    for t in terms:
        template = {
            ("neighbors", False): neighbor_scalar_sum,
            ("neighbors", True): neighbor_vector_sum,
            ("images", False): image_sum,
            ("images", True): image_sum,
            ("walls", True): wall_sum,
        }[t.loop, t.vector]
        if width:
            template = {"neighbors": neighbor_tensor_sum, "images": image_tensor_sum}[t.loop]
        loops.append((t, specialise(template, t.fn, uniform, t.vector, width)))

    def host(inputs, lists, kc):
        x = as3(inputs.x)
        v = x if inputs.v is None else as3(inputs.v)
        kc = np.asarray(kc)
        side = type(inputs.side)(*[np.asarray(a) for a in inputs.side])
        coef = type(inputs.coef)(*[_F(c) for c in inputs.coef])
        nbr = np.asarray(lists.nbr)
        n = x.shape[0]
        wanted = np.ones(n, np.bool_) if lists.rows is None else np.asarray(lists.rows)
        rows = np.flatnonzero(wanted)  # the loops share the wanted rows out evenly
        total = None
        with _LOCK:
            for t, loop in loops:
                if t.loop == "neighbors" and width:
                    out = loop(x, kc, nbr, rows, side, coef)
                elif t.loop == "neighbors":
                    out = loop(x, v, kc, nbr, rows, side, coef, t.include_self)
                elif t.loop == "images":
                    im = lists.images
                    flip = as3(np.asarray(im.flip).astype(_F))
                    row = np.asarray(im.row)
                    out = loop(x, kc, nbr, wanted, row, flip, as3(im.wall), side, coef, up)
                    out = out if t.vector or width else out[:, 0]
                else:
                    walls = type(lists.walls)(*[np.asarray(a, _F) for a in lists.walls])
                    out = loop(x, v, rows, side, coef, walls, dim)
                total = out if total is None else total + out
        return total[:, :dim] if vector else total

    shape = inputs.x.shape if vector else inputs.x.shape[:1] + ((width,) if width else ())
    out = jax.ShapeDtypeStruct(shape, inputs.x.dtype)
    return jax.pure_callback(host, out, inputs, lists, kc, vmap_method="sequential")


# --------------------------------------------------------------------------------------------
# Neighbor build (``jaxsand.sph.neighbors.build``) and wall images
# (``jaxsand.boundary.images.find_images``): searches, no formulas.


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
    """``jaxsand.sph.neighbors.build`` as a compiled loop: (nbr [C, K] int32, max neighbors,
    max occupancy), the same lists in the same order."""
    pad3 = 3 - cfg.dim
    lower = np.array(list(cfg.lower) + [0.0] * pad3, _F)
    edge = (np.array(cfg.upper) - np.array(cfg.lower)) / np.array(cfg.grid_shape)
    edge = np.array(list(edge) + [1.0] * pad3, _F)
    shape = np.array(list(cfg.grid_shape) + [1] * pad3, np.int64)
    r2_max = _F(cfg.search_radius**2)

    def host(x, alive):
        with _LOCK:
            nbr, k, m = _build(
                as3(x), np.asarray(alive), lower, edge, shape, r2_max,
                cfg.neighbors.capacity, cfg.neighbors.cell_capacity,
            )  # fmt: skip
        return nbr, np.int32(k), np.int32(m)

    out = (
        jax.ShapeDtypeStruct((x.shape[0], cfg.neighbors.capacity), jnp.int32),
        jax.ShapeDtypeStruct((), jnp.int32),
        jax.ShapeDtypeStruct((), jnp.int32),
    )
    return jax.pure_callback(host, out, x, alive, vmap_method="sequential")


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
    """``jaxsand.boundary.images.find_images`` as a compiled loop: the same rows in the same
    order, (row [M], flip [M, d], wall [M, d], needed []); ``sets`` from ``face_sets``."""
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
