"""Pair sums over the neighbor lists, in JAX: the generic loops the pair formulas plug into.

A pair formula of the index form (a *term*) reads per-particle scalars from a NamedTuple of
arrays ``side`` at i and j and returns a scalar, or (c_x, c_v) for the vector x_ij c_x + v_ij c_v:

    term(i, j, r2, vx, w, f, hbar, side, coef)                   neighbor terms
    term(i, j, r2, w, f, hbar, z_j, z_image, side, coef)         wall-image terms

with r2 = |x_ij|², vx = v_ij·x_ij, (w, f, hbar) from ``kernels.pair_kernel`` and, for an image
j' = R x_j of j across the walls of an image row, x_ij = x_i − R x_j and z the vertical
coordinates of j and of its image. A tensor term (the component form, ``Term.width``) reads the
pair vector by its components, always three (the third zero in 2D), and returns a tuple of width
scalars, a row of the pass's [C, width] outcome:

    term(i, j, x0, x1, x2, r2, w, f, hbar, side, coef)                                neighbors
    term(i, j, x0, x1, x2, r2, w, f, hbar, z_j, z_image, fl0, fl1, fl2, side, coef)   images

with fl the axes the image row reflects (1.0 / 0.0). ``neighbor_sum`` and ``image_sum`` are the
JAX loops; ``jaxsand.backends.compiled`` holds the same loops compiled, calling the same terms.

"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..backends import PassInputs, PassLists, Term, compiled, compiled_pass
from ..core.formula import F, formula
from ..core.sweep import in_sweep, take_rows
from .kernels import factors, pair_distance, pair_kernel

FAR = 1.0e6  # position of the padding row that empty list slots point to


def pad(field: jnp.ndarray, fill: float) -> jnp.ndarray:
    """Append the padding row (index C) that empty list slots point to: [C, ...] -> [C+1, ...]."""
    row = jnp.full((1,) + field.shape[1:], fill, field.dtype)
    return jnp.concatenate([field, row], axis=0)


class KernelSide(NamedTuple):
    """Per-particle kernel factors (``kernels.factors``): support h, c_w, c_f; [C+1] arrays
    (padded), or floats under Config.uniform_support."""

    h: jnp.ndarray | float
    c_w: jnp.ndarray | float
    c_f: jnp.ndarray | float


def kernel_side(h: jnp.ndarray, cfg) -> KernelSide:
    """The KernelSide of supports h [C] (``safe_support``): padded arrays, or the constants of
    the one support under Config.uniform_support."""
    if cfg.uniform_support:
        return KernelSide(cfg.support, *factors(cfg.support, cfg.dim))
    hp = pad(h, 1.0)
    return KernelSide(hp, *factors(hp, cfg.dim))


class Rows:
    """A padded per-particle array [C+1, ...] as the JAX loops hand it to a term: ``rows[j]`` is
    a[j]. Inside a vmapped batch of runs (``in_sweep``) it is ``take_rows`` (a plain gather over
    the batch), and at the particles' own indices ``own`` (arange(C) and arange(C)[:, None],
    passed as those very arrays) the first C rows, sliced rather than gathered."""

    __slots__ = ("a", "own")

    def __init__(self, a: jnp.ndarray, own: tuple = ()):
        self.a, self.own = a, own

    def __getitem__(self, idx) -> jnp.ndarray:
        if not in_sweep():
            return self.a[idx]
        for o in self.own:
            if idx is o:
                return self.a[: o.shape[0]].reshape(o.shape + self.a.shape[1:])
        return take_rows(self.a, idx)


def _rows(side, own: tuple = ()):
    """The fields of side (a NamedTuple of padded [C+1, ...] arrays; floats are kept) as Rows."""
    return type(side)(*[a if isinstance(a, float) else Rows(a, own) for a in side])


def _at(side: KernelSide, idx) -> tuple:
    return tuple(a if isinstance(a, float) else a[idx] for a in side)


def _kernel(r, ks: KernelSide, i, j, uniform: bool):
    return pair_kernel(r, *_at(ks, i), *_at(ks, j), uniform)


def _pad_side(side, own: tuple = ()):
    return _rows(type(side)(*[pad(a, 0.0) for a in side]), own)


def _assemble(out, x_ij, v_ij):
    """A term's output as a contribution: a scalar as it is, (c_x, c_v) as x_ij c_x + v_ij c_v."""
    if isinstance(out, tuple):
        cx, cv = out
        return cx[..., None] * x_ij + cv[..., None] * v_ij
    return out


def components(a: jnp.ndarray) -> tuple:
    """The three components of vectors a [.., d], as the component form reads them (zeros past
    d)."""
    zero = jnp.zeros_like(a[..., 0])
    return tuple(a[..., k] if k < a.shape[-1] else zero for k in range(3))


def _stacked(out):
    """A tensor term's tuple of components as one array [..., width]; any other outcome as it
    is."""
    return jnp.stack(out, axis=-1) if isinstance(out, tuple) else out


def _columns(fn, cols, mode: str):
    """Σ over the columns of cols [R, K] of fn(col) ([R] indices -> [R, ...], or a tuple of
    [R] components -> [R, width]): a scan over the K columns, or all at once ("dense"). Dense,
    each component is summed on its own before they are stacked, so that no [R, K, width]
    array is made (nor stored for reverse mode)."""
    if mode == "dense":
        out = fn(cols)
        if isinstance(out, tuple):
            return jnp.stack([jnp.sum(c, axis=1) for c in out], axis=-1)
        return jnp.sum(out, axis=1)
    col0 = jax.eval_shape(lambda c: _stacked(fn(c)), cols[:, 0])
    init = jnp.zeros(col0.shape, col0.dtype)
    acc, _ = jax.lax.scan(lambda acc, col: (acc + _stacked(fn(col)), None), init, cols.T)
    return acc


def neighbor_sum(term, x, v, h, nbr, side, coef, cfg, include_self: bool = False, width=0):
    """Σ_j term(i, j, ...) over each particle's neighbor list (and j = i, at r = 0, with
    ``include_self``). x, v [C, d] (v is read only through vx); h [C] supports
    (``safe_support``); nbr [C, K] (C in empty slots); side a NamedTuple of [C] arrays; coef a
    NamedTuple of scalars. Returns [C] or [C, d] as the term is a scalar or a vector term, and
    [C, width] for a tensor term of ``width`` components."""
    c = x.shape[0]
    i = jnp.arange(c)
    own = (i, i[:, None])  # the particles' own rows, read as slices
    ks = _rows(kernel_side(h, cfg), own)
    xp, vp, sp = Rows(pad(x, FAR), own), Rows(pad(v, 0.0), own), _pad_side(side, own)

    def contribution(j):
        ii = own[0] if j.ndim == 1 else own[1]
        x_ij = xp[ii] - xp[j]
        v_ij = vp[ii] - vp[j]
        r2 = jnp.sum(x_ij * x_ij, axis=-1)
        vx = jnp.sum(v_ij * x_ij, axis=-1)
        w, f, hbar = _kernel(pair_distance(r2), ks, ii, j, cfg.uniform_support)
        if width:
            return tuple(term(ii, j, *components(x_ij), r2, w, f, hbar, sp, coef))
        return _assemble(term(ii, j, r2, vx, w, f, hbar, sp, coef), x_ij, v_ij)

    total = _columns(contribution, nbr, cfg.pair_sum)
    if include_self:
        w, f, hbar = _kernel(jnp.zeros(c, x.dtype), ks, i, i, cfg.uniform_support)
        zero = jnp.zeros(c, x.dtype)
        total = total + term(i, i, zero, zero, w, f, hbar, sp, coef)
    return total


@formula
def reflect(y, flip, wall):
    """Thesis walls as mirrors: a coordinate y reflected across the face at ``wall`` where
    flip = 1 (2 wall − y), kept where flip = 0 (exactly either way)."""
    return flip * (F(2.0) * wall - y) + (F(1.0) - flip) * y


def image_sum(term, x, h, nbr, images, side, coef, cfg, vector: bool = False, width: int = 0):
    """Σ over the wall-image rows of ``images`` of term(i, j', ...) for j' the images of i and of
    its neighbors, added into the rows of the particles. x [C, d]; h [C]; nbr [C, K]; side, coef
    as in ``neighbor_sum``. Returns [C], with ``vector`` [C, d]: Σ x_ij' c_x, and for a tensor
    term of ``width`` components [C, width]."""
    c = x.shape[0]
    up = cfg.dim - 1
    ks = _rows(kernel_side(h, cfg))
    xp, sp = Rows(pad(x, FAR)), _pad_side(side)
    rows = images.row
    flip = images.flip.astype(x.dtype)
    nbr_r = take_rows(pad(nbr, c), rows)  # [M, K]; the padding row is empty
    cols = jnp.concatenate([rows[:, None], nbr_r], axis=1)  # the particle itself first

    def contribution(j):
        ii = rows if j.ndim == 1 else rows[:, None]
        fl = flip if j.ndim == 1 else flip[:, None]
        wall = images.wall if j.ndim == 1 else images.wall[:, None]
        x_j = xp[j]
        image = reflect(x_j, fl, wall)
        x_ij = xp[ii] - image
        r2 = jnp.sum(x_ij * x_ij, axis=-1)
        w, f, hbar = _kernel(pair_distance(r2), ks, ii, j, cfg.uniform_support)
        z_j, z_image = x_j[..., up], image[..., up]
        if width:
            fl = jnp.broadcast_to(fl, x_ij.shape)
            return tuple(term(ii, j, *components(x_ij), r2, w, f, hbar, z_j, z_image,
                              *components(fl), sp, coef))  # fmt: skip
        out = term(ii, j, r2, w, f, hbar, z_j, z_image, sp, coef)
        return out[..., None] * x_ij if vector else out

    total = _columns(contribution, cols, cfg.pair_sum)
    return jnp.zeros((c + 1,) + total.shape[1:], total.dtype).at[rows].add(total)[:c]


def wall_sum(term, x, v, side, coef, walls):
    """[C, d] term(i, a, x, v, side, coef, walls) for every particle i and axis a (the walls'
    share of a pass, ``jaxsand.boundary.walls``). x, v [C, d]; side [C] arrays."""
    i = jnp.arange(x.shape[0])
    return jnp.stack([term(i, a, x, v, side, coef, walls) for a in range(x.shape[1])], axis=-1)


def _reference(terms: tuple[Term, ...]):
    """The JAX loops of a pass: the sum of its terms."""

    def run(inputs: PassInputs, lists: PassLists, cfg):
        v = jnp.zeros_like(inputs.x) if inputs.v is None else inputs.v
        x, h, side, coef = inputs.x, inputs.h, inputs.side, inputs.coef
        total = None
        for t in terms:
            if t.loop == "neighbors":
                out = neighbor_sum(
                    t.fn, x, v, h, lists.nbr, side, coef, cfg, t.include_self, t.width
                )
            elif t.loop == "images":
                out = image_sum(
                    t.fn, x, h, lists.nbr, lists.images, side, coef, cfg, t.vector, t.width
                )
            else:
                out = wall_sum(t.fn, x, v, side, coef, lists.walls)
            total = out if total is None else total + out
        if lists.rows is None:
            return total
        return jnp.where(lists.rows.reshape((-1,) + (1,) * (total.ndim - 1)), total, 0.0)

    return run


def kernel_rows(h, cfg) -> jnp.ndarray:
    """[C, 3] the kernel factors (h, c_w, c_f) of every particle, as the compiled loops read them
    (the one support on every row under Config.uniform_support). h [C] (``safe_support``)."""
    if cfg.uniform_support:
        h = jnp.full_like(h, cfg.support)
    return jnp.stack([h, *factors(h, cfg.dim)], axis=1)


def pair_pass(*terms: Term):
    """A pass: the sum of ``terms`` (``jaxsand.backends.Term``), ``f(PassInputs, PassLists, cfg)``
    -> [C] or [C, d], run by the compiled loops or by these JAX loops as the Config's backend says
    (``jaxsand.backends.compiled_pass``)."""
    vector, width = terms[0].vector, terms[0].width
    if any(t.vector != vector or t.width != width for t in terms):
        raise ValueError("the terms of one pass are all scalar, all vector or all tensor terms "
                         "of one width")  # fmt: skip

    def forward(inputs, lists, cfg):
        kc = kernel_rows(inputs.h, cfg)
        return compiled.run_terms(terms, inputs, lists, kc, cfg, vector)

    return compiled_pass(_reference(terms), forward)
