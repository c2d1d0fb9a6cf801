"""Kernel properties and the free pool."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsand.core.state import FREE, WATER, allocate, empty_state, place, release
from jaxsand.sph import kernels


@pytest.mark.parametrize("dim", [2, 3])
def test_kernel_normalised_and_gradient_points_inward(dim):
    h = 0.7
    r = np.linspace(0.0, h, 20001)
    w = np.asarray(kernels.w(jnp.asarray(r), h, dim))
    shell = 2 * np.pi * r if dim == 2 else 4 * np.pi * r**2
    assert np.trapezoid(w * shell, r) == pytest.approx(1.0, rel=1e-4)
    f = np.asarray(kernels.grad_w_factor(jnp.asarray(r[1:-1]), h, dim))
    assert np.all(f < 0)  # ∇W = F x_ij points from i towards j's side: W falls with r
    # the factor equals dW/dr / r, checked against autodiff
    dw = jax.vmap(jax.grad(lambda rr: kernels.w(rr, h, dim)))(jnp.asarray(r[1:-1]))
    np.testing.assert_allclose(f * r[1:-1], np.asarray(dw), rtol=1e-3, atol=1e-5)


def test_allocate_never_writes_out_of_bounds_and_flags_exhaustion():
    s = empty_state(8, 2)
    s = s._replace(kind=s.kind.at[:6].set(WATER))
    request = jnp.zeros(8, bool).at[jnp.array([0, 2, 5])].set(True)
    alloc = jax.jit(allocate, static_argnames="max_new")(s, request, max_new=3)
    assert bool(alloc.exhausted)  # 3 requests, 2 free slots
    assert np.asarray(alloc.granted).tolist() == [True, True, False]
    assert sorted(np.asarray(alloc.slot)[:2].tolist()) == [6, 7]
    assert int(alloc.slot[2]) == 8  # out of range: dropped on write
    s2 = place(s, alloc.slot, kind=jnp.full(3, WATER), mass=jnp.ones(3))
    assert int(jnp.sum(s2.kind == FREE)) == 0 and float(jnp.sum(s2.mass)) == 2.0
    ok = allocate(s, request.at[5].set(False), max_new=3)
    assert not bool(ok.exhausted)


def test_release_zeroes_fields():
    s = empty_state(4, 3)
    s = s._replace(kind=s.kind.at[:].set(WATER), mass=s.mass.at[:].set(1.0))
    s = release(s, jnp.array([False, True, False, True]))
    assert np.asarray(s.kind).tolist() == [WATER, FREE, WATER, FREE]
    assert np.asarray(s.mass).tolist() == [1.0, 0.0, 1.0, 0.0]
