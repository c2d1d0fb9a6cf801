"""Compiled pair loops for the CPU (Config.backend = "numba"); with ``backends.search`` (the
neighbor build and the search for wall images) the only modules that import numba.

The loops are generic: a loop over each particle's neighbor list and a loop over the rows of wall
images, each in a scalar, a vector and a tensor form (a term of the component form that gives
WIDTH scalars, ``jaxsand.sph.pairs``), and a loop over particles and axes for the walls'
viscosity. They gather the pair geometry (x_ij, r², v_ij·x_ij, the kernel of
``kernels.pair_kernel``, the mirror images of ``pairs.reflect``), call a *term* (a pair formula of
the index form, ``jaxsand.sph.pairs``) and accumulate; a pass specialises them to its terms
(``Term``). No physics is written here: every formula a loop calls is the registered function of
its module (``jaxsand.core.formula``), compiled with the vocabulary rebound to scalars.

The loops run in parallel over the wanted particles (``PassLists.rows``, shared out evenly by
numba's prange, on one thread below SERIAL_ROWS of them; the other rows are zero), read each
neighbor once, stop at the end of a list and are vectorised over the neighbors; they are written
for three dimensions (2D arrays are padded with a zero third coordinate) and in float32. Their
arguments and results cross into the host as one flat buffer per dtype (``callback``).
Compiled code is cached on disk under a name that carries a hash of the formulas' sources, so
that an edited formula is compiled again.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import math
import threading
import types

import jax
import jax.numpy as jnp
import numba
import numpy as np

from ..core.formula import FORMULAS

_LOCK = threading.Lock()  # numba's thread pool serves one caller at a time
# Below this many rows a loop runs on one thread: starting the others costs more than they save
# (docs/benchmarks.md, "Small scenes").
SERIAL_ROWS = 1024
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


def threads(rows: int) -> int:
    """The threads a loop over ``rows`` rows runs on: one below SERIAL_ROWS, else all."""
    return 1 if rows < SERIAL_ROWS else numba.config.NUMBA_NUM_THREADS


# --------------------------------------------------------------------------------------------
# Inputs.


def as3(a, fill=0) -> np.ndarray:
    """[C, d] -> [C, 3] (a 2D array gets a third column of ``fill``)."""
    a = np.asarray(a)
    if a.shape[1] == 3:
        return a
    return np.concatenate([a, np.full((a.shape[0], 3 - a.shape[1]), fill, a.dtype)], axis=1)


_ALONE = 1 << 16  # elements: an array this large is passed as it is, not copied into a buffer


def _layout(leaves) -> list:
    """How ``callback`` joins leaves (arrays or ShapeDtypeStructs): [(key, [(leaf index, shape)])],
    one entry per dtype (key its name) and one per leaf of more than _ALONE elements (key
    ("alone", index))."""
    groups: dict = {}
    for k, a in enumerate(leaves):
        key = ("alone", k) if math.prod(a.shape) > _ALONE else jnp.dtype(a.dtype).name
        groups.setdefault(key, []).append((k, a.shape))
    return list(groups.items())


def _join(leaves, layout, xp) -> list:
    """The leaves as the buffers of ``layout``, by the array module ``xp`` (numpy or jax.numpy)."""
    return [
        xp.asarray(leaves[items[0][0]])
        if key[0] == "alone"
        else xp.concatenate([xp.ravel(xp.asarray(leaves[k], key)) for k, _ in items])
        for key, items in layout
    ]


def _split(buffers, layout) -> list:
    """The leaves back from the buffers of ``layout`` (views of them)."""
    leaves = {}
    for buf, (key, items) in zip(buffers, layout, strict=True):
        start = 0
        for k, shape in items:
            size = math.prod(shape)
            leaves[k] = buf if key[0] == "alone" else buf[start : start + size].reshape(shape)
            start += size
    return [leaves[k] for k in range(len(leaves))]


def callback(host, out, *args):
    """``jax.pure_callback(host, out, *args, vmap_method="sequential")`` with the leaves of args
    and of the result passed as one flat buffer per dtype (arrays of more than _ALONE elements as
    they are): each operand of a host callback costs about 30 µs, as much as the loops of a
    small scene (docs/benchmarks.md, "Small scenes")."""
    leaves, tree = jax.tree.flatten(args)
    layout = _layout([jnp.asarray(a) for a in leaves])
    out_leaves, out_tree = jax.tree.flatten(out)
    out_layout = _layout(out_leaves)
    out_buffers = [
        out_leaves[items[0][0]]
        if key[0] == "alone"
        else jax.ShapeDtypeStruct((sum(math.prod(shape) for _, shape in items),), key)
        for key, items in out_layout
    ]

    def joined_host(*buffers):
        result = host(*jax.tree.unflatten(tree, _split([np.asarray(b) for b in buffers], layout)))
        result = [np.asarray(r) for r in jax.tree.leaves(result)]
        for k, (got, want) in enumerate(zip(result, out_leaves, strict=True)):
            if got.shape != tuple(want.shape) or got.dtype != want.dtype:
                raise RuntimeError(
                    f"host callback {getattr(host, '__qualname__', host)} returned {got.dtype}"
                    f"{list(got.shape)} as result {k}, declared {jnp.dtype(want.dtype)}"
                    f"{list(want.shape)}"
                )
        return _join(result, out_layout, np)

    buffers = _join(leaves, layout, jnp)
    joined = jax.pure_callback(joined_host, out_buffers, *buffers, vmap_method="sequential")
    return jax.tree.unflatten(out_tree, _split(joined, out_layout))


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
    components, over the list of each particle of ``rows`` (the pair vectors of the component
    form vanish at j = i); zero on the other rows."""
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
            numba.set_num_threads(threads(rows.shape[0]))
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
    return callback(host, out, inputs, lists, kc)
