"""Sand after the thesis (§3.3, SandConfig.model = "clusters"): strain rate, frictional stress,
Mohr–Coulomb yield, rigid clusters, rigid-body motion, stress divergence, wall friction and the
composed sand stage.

Reference values come from outside the code under test: scipy's connected components, closed-form
yield thresholds, Newton–Euler rigid-body balances, the analytic parabola of a thrown body, and
Coulomb's stopping distance v0²/(2 μ g).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import box_config as _box_config
from helpers import fill_state, lattice
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from jaxsand import rollout as ro
from jaxsand.boundary.friction import floor_friction
from jaxsand.core.errors import raised
from jaxsand.core.params import Config, NeighborConfig, Params, make_params
from jaxsand.core.state import SAND, WATER
from jaxsand.physics import motion, water
from jaxsand.physics.sand import clusters, law, stage
from jaxsand.physics.sand import rigid as rb
from jaxsand.sph import neighbors


def box_config(*args, **options) -> Config:
    """``helpers.box_config`` with the thesis's sand model."""
    return _box_config(*args, **options).replace(sand={"model": "clusters"})


# module-level jit: compiled once per static configuration and shared by the tests
_clusters = jax.jit(clusters.rigid_clusters, static_argnames=("cfg",))
_grad_v = jax.jit(stage.velocity_gradient, static_argnames=("cfg",))
_divergence = jax.jit(stage.stress_divergence_acceleration, static_argnames=("cfg",))
_update = jax.jit(rb.rigid_body_update, static_argnames=("dim",))
_motion = jax.jit(rb.rigid_body_motion, static_argnames=("dim",))
_friction = jax.jit(floor_friction, static_argnames=("cfg",))
_build = jax.jit(neighbors.build, static_argnames=("cfg",))


class SandStep(NamedTuple):
    x: jnp.ndarray
    v: jnp.ndarray
    rigid_weight: jnp.ndarray


def sand_step(s, nbr, rho, force, params, cfg):
    """One step of the sand alone: its stage (``stage.sand_forces``, with the accelerations
    force/m of everything else) and the integration of the step (``motion.integrate``)."""
    images = water.wall_images(s, cfg)
    m = jnp.where(s.mass > 0, s.mass, 1.0)[:, None]
    forces, report = stage.sand_forces(s, nbr, images, rho, force / m, params, cfg)
    sand = (s.kind == SAND)[:, None]
    rig = (forces.rigid_weight, forces.rigid, forces.labels)
    x, v = motion.integrate(s.x, s.v, s.mass, forces.acceleration, cfg.dt, cfg.dim, rig)
    return SandStep(jnp.where(sand, x, s.x), jnp.where(sand, v, s.v), forces.rigid_weight), report


_stage = jax.jit(sand_step, static_argnames=("cfg",))


# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------


def make_state(x, cfg: Config, kind=None, v=None, mass=None, h=None, dtype=jnp.float32):
    """(A state holding the particles x [n, d] in the first n of cfg.capacity slots (sand of
    1600 kg/m³ at rest with the support cfg.support unless told otherwise), its neighbor list)."""
    x = np.asarray(x, np.float64)
    d = x.shape[1]
    s = fill_state(
        x,
        cfg.capacity,
        kind=SAND if kind is None else kind,
        mass=1600.0 * cfg.spacing**d if mass is None else mass,
        h=cfg.support if h is None else h,
        v=v,
        dtype=dtype,
    )
    b = _build(s.x, s.alive, cfg)
    assert int(b.max_neighbors) <= cfg.neighbors.capacity, "test neighbor capacity too small"
    assert int(b.max_occupancy) <= cfg.neighbors.cell_capacity, "test cell capacity too small"
    return s, b.nbr


def params64(**kw) -> Params:
    p = make_params(**kw)
    return jax.tree.map(lambda a: jnp.asarray(np.float64(a), jnp.float64), p)


def sym(rng, d):
    a = rng.normal(size=(d, d))
    return 0.5 * (a + a.T)


# ---------------------------------------------------------------------------------------------
# (a) rigid clusters against scipy
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dim,h", [(2, 0.052), (3, 0.134)])
def test_clusters_match_scipy(dim, h):
    rng = np.random.default_rng(10 + dim)
    n, c = 300, 320  # 20 free slots
    x = rng.uniform(0.0, 1.0, size=(n, dim))
    kind = np.where(rng.uniform(size=n) < 0.1, WATER, SAND)
    rigid_in = rng.uniform(size=c) < 0.75  # some water and free slots flagged too: must be ignored
    cfg = box_config(
        dim=dim,
        upper=1.0,
        capacity=c,
        spacing=0.5 * h,
        support=h,
        dt=1e-3,
        neighbors=NeighborConfig(capacity=32, cell_capacity=48),
    )
    s, nbr = make_state(x, cfg, kind=kind)
    out = _clusters(s, nbr, jnp.asarray(rigid_in), cfg)
    labels = np.asarray(out.labels)

    # brute-force graph over the rigid sand particles, connected components by scipy
    node = rigid_in[:n] & (kind == SAND)
    r = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=-1)
    adj = (r < h) & node[:, None] & node[None, :] & ~np.eye(n, dtype=bool)
    i, j = np.nonzero(adj)
    n_comp, comp = connected_components(coo_matrix((np.ones(i.size), (i, j)), shape=(n, n)))
    expected = np.full(c, c)
    for k in range(n_comp):
        members = np.nonzero((comp == k) & node)[0]
        if members.size:
            expected[members] = members.min()
    assert np.array_equal(labels, expected)
    # the same partitions, as sets
    ours = {frozenset(np.nonzero(labels == lab)[0]) for lab in set(labels[labels < c])}
    ref = {frozenset(np.nonzero((comp == k) & node)[0]) for k in range(n_comp)} - {frozenset()}
    assert ours == ref
    assert int(out.count) == len(ref)
    assert len(ref) > 10 and max(len(s) for s in ref) > 10  # a non-trivial graph
    assert int(out.rounds) < 20


@pytest.mark.parametrize("order", ["reversed", "random"])
def test_clusters_long_chain_converges_in_few_rounds(order):
    n = 256
    dx = 0.01
    cfg = box_config(
        dim=2,
        upper=(3.0, 0.1),
        capacity=n,
        spacing=dx,
        support=1.5 * dx,
        dt=1e-3,
        neighbors=NeighborConfig(capacity=8, cell_capacity=8),
    )
    pos = np.arange(n) if order == "reversed" else np.random.default_rng(3).permutation(n)
    slot_pos = (n - 1 - pos) if order == "reversed" else pos
    x = np.stack([0.05 + slot_pos * dx, np.full(n, 0.05)], axis=-1)
    s, nbr = make_state(x, cfg)
    out = _clusters(s, nbr, jnp.ones(n, bool), cfg)
    assert np.all(np.asarray(out.labels) == 0)
    assert int(out.count) == 1
    # plain label propagation would need ~n = 256 rounds on the reversed chain
    assert int(out.rounds) <= 2 * int(np.log2(n)) + 4


# ---------------------------------------------------------------------------------------------
# (b) velocity gradient
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dim", [2, 3])
def test_velocity_gradient_exact_for_linear_field(dim):
    rng = np.random.default_rng(dim)
    dx = 0.1
    shape = (10, 8) if dim == 2 else (5, 5, 4)
    x = lattice(shape, dx, origin=0.3) + rng.uniform(-0.1, 0.1, size=(np.prod(shape), dim)) * dx
    n = x.shape[0]
    x = np.concatenate([x, np.full((1, dim), 0.9 if dim == 3 else 1.5)])  # one isolated particle
    kind = np.where(x[:, 0] > x[:n, 0].max() - 2.5 * dx, WATER, SAND)  # a water region beside
    kind[-1] = SAND
    a = rng.normal(size=(dim, dim))
    b = rng.normal(size=dim)
    v = x @ a.T + b
    v[kind == WATER] = rng.normal(size=(np.sum(kind == WATER), dim)) * 50.0  # must not matter
    cfg = box_config(
        dim=dim,
        upper=2.0,
        capacity=n + 4,
        spacing=dx,
        support=2.0 * dx,
        dt=1e-3,
        neighbors=NeighborConfig(capacity=40, cell_capacity=40),
    )
    s, nbr = make_state(x, cfg, kind=kind, v=v)
    rho = jnp.asarray(rng.uniform(1500.0, 1700.0, size=cfg.capacity), jnp.float32)
    g = np.asarray(_grad_v(s, nbr, rho, cfg))
    assert np.all(np.isfinite(g))
    is_sand = np.zeros(cfg.capacity, bool)
    is_sand[: n + 1] = kind == SAND
    is_sand[n] = False  # the isolated particle: checked below
    err = np.abs(g[is_sand] - a).max() / np.abs(a).max()
    assert err < 1e-4, err  # every sand particle, free surface and corners included
    assert np.all(g[~is_sand] == 0.0)


# ---------------------------------------------------------------------------------------------
# (c) frictional stress
# ---------------------------------------------------------------------------------------------


def simple_shear(dim, rate):
    d = np.zeros((dim, dim))
    d[0, 1] = d[1, 0] = 0.5 * rate
    return d


@pytest.mark.parametrize("dim", [2, 3])
def test_frictional_stress_simple_shear(dim):
    phi, p, rate = np.deg2rad(33.0), 2500.0, 3.7
    d = simple_shear(dim, rate) + 0.4 * np.eye(dim)  # an isotropic part must not matter
    s = np.asarray(law.frictional_stress(jnp.asarray(d), jnp.asarray(p), jnp.asarray(phi), dim))
    assert abs(np.trace(s)) < 1e-9 * p
    # eq. (8) with sqrt(1/3) in 2D and 3D: ‖σ_f‖_F = sqrt(3) sin φ p
    np.testing.assert_allclose(np.linalg.norm(s), np.sqrt(3.0) * np.sin(phi) * p, rtol=1e-6)
    # simple shear: the shear stress on the shear plane is sqrt(3/2) sin φ p in 2D and 3D alike
    # (a 2D run is a plane-strain slice of the 3D model), the normal stress on it is the pressure
    np.testing.assert_allclose(s[0, 1], np.sqrt(1.5) * np.sin(phi) * p, rtol=1e-6)
    np.testing.assert_allclose(s[0, 0], 0.0, atol=1e-6 * p)
    # rate independent: ten times the shear rate, the same stress
    s10 = law.frictional_stress(jnp.asarray(10 * d), jnp.asarray(p), jnp.asarray(phi), dim)
    np.testing.assert_allclose(np.asarray(s10), s, rtol=1e-5, atol=1e-6 * p)
    # dissipative in the tension-positive convention: σ_f : D > 0
    assert np.sum(s * d) > 0
    if dim == 2:
        # the Mohr circle of −pI + σ_f: radius sqrt(3/2) sin φ · p around −p
        ev = np.linalg.eigvalsh(s - p * np.eye(2))
        np.testing.assert_allclose(0.5 * (ev[1] - ev[0]), np.sqrt(1.5) * np.sin(phi) * p, rtol=1e-6)
        np.testing.assert_allclose(0.5 * (ev[1] + ev[0]), -p, rtol=1e-6)


def test_yield_surface_is_the_frictional_stress_surface():
    """A trial stress just inside the surface eq. (8) lives on is rigid, just outside flows."""
    phi, c = np.deg2rad(28.0), 150.0
    rng = np.random.default_rng(3)
    for dim in (2, 3):
        for _ in range(5):
            p = rng.uniform(100.0, 3000.0)
            d = sym(rng, dim)
            sig_f = np.asarray(
                law.frictional_stress(
                    jnp.asarray(d), jnp.asarray(p + c / np.sin(phi)), jnp.asarray(phi), dim
                ),
                np.float64,
            )
            for scale, rigid in ((0.999, True), (1.001, False)):
                trial = scale * sig_f - p * np.eye(dim)
                m = float(
                    law.mohr_coulomb_margin(jnp.asarray(trial), jnp.asarray(phi), jnp.asarray(c))
                )
                assert (m > 0) == rigid, (dim, scale, m)


def test_frictional_stress_nan_free_at_rest():
    phi = jnp.asarray(0.5)
    for dim in (2, 3):
        zero = jnp.zeros((dim, dim))
        s = law.frictional_stress(zero, jnp.asarray(1000.0), phi, dim)
        assert np.all(np.asarray(s) == 0.0)
        w = jnp.asarray(np.random.default_rng(0).normal(size=(dim, dim)))

        def f(d, p, ph, dim=dim, w=w):
            return jnp.sum(w * law.frictional_stress(d, p, ph, dim))

        grads = jax.grad(f, argnums=(0, 1, 2))(zero, jnp.asarray(1000.0), phi)
        assert all(np.all(np.isfinite(np.asarray(gr))) for gr in grads)
        gm = jax.grad(lambda d: law.mohr_coulomb_margin(d, phi, 10.0))(zero)
        assert np.all(np.isfinite(np.asarray(gm)))


def test_friction_dissipates_kinetic_energy():
    """Power Σ m v·a of the frictional stress alone is negative for a shear flow."""
    dx = 0.1
    x = lattice((12, 10), dx, origin=0.5)
    v = np.stack([np.sin(np.pi * (x[:, 1] - 0.5) / 0.9), np.zeros(len(x))], axis=-1)
    cfg = box_config(
        dim=2,
        upper=2.0,
        capacity=len(x),
        spacing=dx,
        support=2 * dx,
        dt=1e-3,
        neighbors=NeighborConfig(capacity=16, cell_capacity=16),
    )
    s, nbr = make_state(x, cfg, v=v)
    rho = jnp.full(cfg.capacity, 1600.0)
    d_rate = law.strain_rate(_grad_v(s, nbr, rho, cfg))
    sig = law.frictional_stress(d_rate, jnp.full(cfg.capacity, 3000.0), jnp.asarray(0.6), 2)
    a = np.asarray(_divergence(s, nbr, rho, sig, cfg))
    power = np.sum(np.asarray(s.mass)[:, None] * np.asarray(s.v) * a)
    scale = np.sum(np.asarray(s.mass)[:, None] * np.abs(np.asarray(s.v) * a))
    assert power < -0.3 * scale


# ---------------------------------------------------------------------------------------------
# (d) Mohr–Coulomb yield test
# ---------------------------------------------------------------------------------------------

RHO, DX, DT = 1600.0, 0.01, 1e-4


def margin(d, p, phi, c):
    sig_r = law.rigid_stress(jnp.asarray(d), jnp.asarray(RHO), DX, DT)
    sig = law.trial_stress(jnp.asarray(p), sig_r)
    return float(law.mohr_coulomb_margin(sig, jnp.asarray(phi), jnp.asarray(c)))


@pytest.mark.parametrize("dim", [2, 3])
def test_yield_rest_shear_and_cohesion_threshold(dim):
    phi, p = np.deg2rad(30.0), 800.0
    rest = np.zeros((dim, dim))
    assert margin(rest, p, phi, 0.0) > 0  # at rest under pressure: rigid
    np.testing.assert_allclose(margin(rest, p, phi, 0.0), np.sin(phi) * p, rtol=1e-6)
    rate = 5.0
    shear = simple_shear(dim, rate)
    assert margin(shear, p, phi, 0.0) < 0  # fast shear, no cohesion: flowing
    # closed form (eqs. 10–12): the trial deviator is σ_r = ρ Δx² D/Δt with
    # ‖D‖_F = γ̇/√2, and the particle is rigid iff c > ‖σ_r‖_F/sqrt(3) − sin φ p
    c_star = RHO * DX**2 * rate / (np.sqrt(2.0) * DT) / np.sqrt(3.0) - np.sin(phi) * p
    assert c_star > 0
    assert margin(shear, p, phi, 1.001 * c_star) > 0
    assert margin(shear, p, phi, 0.999 * c_star) < 0
    # tension: dilation lowers the confining pressure P = p − ρ Δx² tr D/(d Δt), so sand that is
    # pulled apart fails even without shear, and compressed sand holds
    eps = 1.5 * p * DT / (RHO * DX**2)
    assert margin(eps * np.eye(dim), p, phi, 0.0) < 0
    assert margin(-eps * np.eye(dim), p, phi, 0.0) > 0


def test_smooth_rigid_weight():
    t = 50.0
    m = jnp.asarray([-1e4, -t, 0.0, t, 1e4])
    w = np.asarray(law.rigid_weight(m, jnp.asarray(t), smooth=True))
    np.testing.assert_allclose(w, [0.0, 1 / (1 + np.e), 0.5, 1 / (1 + np.exp(-1)), 1.0], atol=1e-6)
    hard = np.asarray(law.rigid_weight(m, jnp.asarray(t), smooth=False))
    assert np.array_equal(hard, [0, 0, 0, 1, 1])


# ---------------------------------------------------------------------------------------------
# (e) rigid-body motion
# ---------------------------------------------------------------------------------------------


def cluster_sums(x, v, m, f, members):
    """Newton–Euler reference in numpy: M, X, P, L about X, F, τ about X of one cluster."""
    xm, vm, mm, fm = x[members], v[members], m[members], f[members]
    mass = mm.sum()
    com = (mm[:, None] * xm).sum(0) / mass
    r = xm - com
    crs = (lambda a, b: a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]) if x.shape[1] == 2 else np.cross
    return dict(
        P=(mm[:, None] * vm).sum(0),
        L=(mm.reshape(-1, *[1] * (x.shape[1] - 2)) * crs(r, vm)).sum(0),
        F=fm.sum(0),
        tau=crs(r, fm).sum(0),
        com=com,
    )


def cluster_setup(dim, rng):
    n = 40
    x = rng.normal(size=(n, dim))
    v = rng.normal(size=(n, dim))
    m = rng.uniform(0.5, 2.0, size=n)
    groups = np.repeat(np.arange(5), 8)  # 0..3 clusters, 4: flowing
    rigid = groups < 4
    groups[7] = 9  # a single-particle cluster: moves as a point
    rigid[7] = True
    x[16:24] = x[16] + np.outer(np.linspace(-1, 1, 8), rng.normal(size=dim))  # collinear cluster
    labels = np.full(n, n)
    for g in np.unique(groups[rigid]):
        members = np.nonzero((groups == g) & rigid)[0]
        labels[members] = members.min()
    return x, v, m, rigid, labels, groups


@pytest.mark.parametrize("dim", [2, 3])
def test_rigid_update_conserves_momentum_and_obeys_newton_euler(dim):
    with jax.enable_x64(True):
        rng = np.random.default_rng(20 + dim)
        x, v, m, rigid, labels, groups = cluster_setup(dim, rng)
        dt = 0.01
        args = [jnp.asarray(a) for a in (x, v, m)]
        for f in (np.zeros_like(x), rng.normal(size=x.shape)):
            v_new = np.asarray(
                _update(*args, jnp.asarray(f), jnp.asarray(labels), jnp.asarray(rigid), dt, dim)
            )
            assert np.array_equal(v_new[~rigid], v[~rigid])
            for lab in np.unique(labels[rigid]):
                members = labels == lab
                before = cluster_sums(x, v, m, f, members)
                after = cluster_sums(x, v_new, m, f, members)
                np.testing.assert_allclose(
                    after["P"], before["P"] + dt * before["F"], rtol=1e-10, atol=1e-10
                )
                if members.sum() == 1:
                    np.testing.assert_allclose(
                        v_new[members],
                        v[members] + dt * f[members] / m[members][:, None],
                        rtol=1e-12,
                    )
                    continue
                collinear = 16 <= np.nonzero(members)[0][0] < 24
                expected_l = before["L"] + dt * before["tau"]
                if collinear and dim == 3:
                    # no inertia about the axis: L has no axial component, the rest is kept
                    axis = x[17] - x[16]
                    axis /= np.linalg.norm(axis)
                    expected_l = expected_l - axis * (expected_l @ axis)
                np.testing.assert_allclose(after["L"], expected_l, rtol=1e-8, atol=1e-8)
                # the new velocities are a rigid motion: (v_i − v_j)·(x_i − x_j) = 0
                xi, vi = x[members], v_new[members]
                dots = np.einsum("ijd,ijd->ij", xi[:, None] - xi[None], vi[:, None] - vi[None])
                assert np.abs(dots).max() < 1e-10


def spinning_block(dim):
    dx = 0.05
    shape = (6, 4) if dim == 2 else (4, 3, 2)
    x = lattice(shape, dx)
    x = x - x.mean(0) + 1.0
    n = len(x)
    m = np.full(n, 1.0)
    if dim == 2:
        omega = 4.0
        v = np.array([1.0, 2.0]) + omega * np.stack([-(x[:, 1] - 1.0), x[:, 0] - 1.0], -1)
    else:
        omega = np.array([1.0, 3.0, 2.0])  # not a principal axis: the body tumbles
        v = np.array([1.0, 0.5, 2.0]) + np.cross(omega, x - 1.0)
    return x, v, m


def pair_distances(x):
    return np.linalg.norm(x[:, None] - x[None], axis=-1)[np.triu_indices(len(x), 1)]


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("x64", [False, True])
def test_spinning_block_stays_rigid(dim, x64):
    """A block thrown with a spin under gravity, 300 steps of Δt = 1 ms."""
    with jax.enable_x64(x64):
        dtype = jnp.float64 if x64 else jnp.float32
        tol = 1e-10 if x64 else 1e-4  # float32: positions near 1 m round at 6e-8 m per step
        x0, v0, m = spinning_block(dim)
        n = len(x0)
        labels = jnp.zeros(n, jnp.int32)
        rigid = jnp.ones(n, bool)
        g = np.zeros(dim)
        g[-1] = -9.81
        f = jnp.asarray(m[:, None] * g, dtype)
        dt, steps = 1e-3, 300
        mj = jnp.asarray(m, dtype)
        l0 = cluster_sums(x0, v0, m, np.zeros_like(x0), slice(None))["L"]
        d0 = pair_distances(x0)

        def run(x, v, exact):
            def body(c, _):
                x, v = c
                if exact:
                    mo = rb.rigid_body_motion(x, v, mj, f, labels, rigid, dt, dim)
                    return (mo.x, mo.v), None
                v = rb.rigid_body_update(x, v, mj, f, labels, rigid, dt, dim)
                return (x + dt * v, v), None

            return jax.lax.scan(body, (x, v), None, length=steps)[0]

        run = jax.jit(run, static_argnames="exact")
        xe, ve, xr, vr = (
            np.asarray(a, np.float64)
            for a in (
                *run(jnp.asarray(x0, dtype), jnp.asarray(v0, dtype), exact=False),
                *run(jnp.asarray(x0, dtype), jnp.asarray(v0, dtype), exact=True),
            )
        )
    # gravity exerts no torque about the centre of mass: L is kept by both integrators
    for xs, vs in ((xe, ve), (xr, vr)):
        l_end = cluster_sums(xs, vs, m, np.zeros_like(xs), slice(None))["L"]
        assert np.abs(l_end - l0).max() < 0.1 * tol * np.abs(l0).max()
    # explicit x += Δt v stretches the block: r ← (1 + Δt [ω]×) r, by sqrt(1 + (Δt ω)²) per step
    # in 2D (L = I ω is fixed, so ω falls as I grows)
    ratio = pair_distances(xe) / d0
    assert np.abs(ratio - 1).max() > 20 * tol or not x64 and np.abs(ratio - 1).max() > 1e-3
    if dim == 2:
        scale, w = 1.0, 4.0
        for _ in range(steps):
            s2 = 1.0 + (dt * w) ** 2
            scale *= np.sqrt(s2)
            w /= s2
        assert np.abs(ratio - scale).max() < tol
    # exact rotation: distances kept, centre of mass on the symplectic-Euler parabola
    assert np.abs(pair_distances(xr) / d0 - 1).max() < tol
    com_ref = x0.mean(0) + v0.mean(0) * steps * dt + g * dt * dt * steps * (steps + 1) / 2
    assert np.abs(xr.mean(0) - com_ref).max() < tol


# ---------------------------------------------------------------------------------------------
# (f) stress divergence conserves momentum
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dim", [2, 3])
def test_stress_divergence_conserves_momentum(dim):
    rng = np.random.default_rng(30 + dim)
    n = 250
    x = rng.uniform(0.0, 1.0, size=(n, dim))
    kind = np.where(rng.uniform(size=n) < 0.2, WATER, SAND)
    h = 0.15 if dim == 2 else 0.25
    cfg = box_config(
        dim=dim,
        upper=1.0,
        capacity=n + 6,
        spacing=h / 2,
        support=h,
        dt=1e-3,
        neighbors=NeighborConfig(capacity=96, cell_capacity=96),
    )
    s, nbr = make_state(
        x, cfg, kind=kind, mass=rng.uniform(0.5, 2.0, size=n), h=rng.uniform(0.7, 1.0, size=n) * h
    )
    sig = jnp.asarray(np.stack([sym(rng, dim) * 1e3 for _ in range(cfg.capacity)]), jnp.float32)
    rho = jnp.asarray(rng.uniform(1400.0, 1800.0, size=cfg.capacity), jnp.float32)
    a = np.asarray(_divergence(s, nbr, rho, sig, cfg), np.float64)
    ma = np.asarray(s.mass, np.float64)[:, None] * a
    assert np.abs(ma.sum(0)).max() < 1e-5 * np.abs(ma).sum()
    assert np.all(a[n:] == 0) and np.all(a[:n][kind == WATER] == 0)
    assert np.abs(a[:n][kind == SAND]).max() > 0


# ---------------------------------------------------------------------------------------------
# (9) wall friction
# ---------------------------------------------------------------------------------------------

WALL_CFG = box_config(
    dim=2,
    upper=1.0,
    capacity=4,
    spacing=0.01,
    support=0.02,
    dt=1e-4,
    neighbors=NeighborConfig(capacity=4, cell_capacity=4),
)


def test_floor_friction_rule():
    g, mu, dt = 9.81, 0.6, WALL_CFG.dt
    x = jnp.asarray([[0.5, 0.005], [0.5, 0.005], [0.5, 0.5], [0.005, 0.5]])
    push = 0.3 * mu * g * dt  # a tangential kick below the static limit
    v = jnp.asarray([[push, 0.0], [3.0, -0.1], [3.0, 0.0], [0.0, 2.0]])
    wall_acc = jnp.asarray([[0.0, g], [0.0, g], [0.0, 0.0], [g, 0.0]])
    dv = np.asarray(_friction(x, v, wall_acc, dt, jnp.asarray(mu), WALL_CFG))
    np.testing.assert_allclose(dv[0], [-push, 0.0], atol=1e-9)  # at rest stays at rest
    np.testing.assert_allclose(dv[1], [-mu * g * dt, 0.0], atol=1e-6)  # sliding: μ N (float32
    np.testing.assert_allclose(dv[2], 0.0)  # far from walls: nothing              at |v| = 3)
    np.testing.assert_allclose(dv[3], [0.0, -mu * g * dt], atol=1e-6)  # side wall
    # a particle that would cross the floor adds its approach velocity to the normal impulse
    xc = jnp.asarray([[0.5, 0.001]] * 4)
    vc = jnp.asarray([[3.0, -20.0]] * 4)
    dvc = np.asarray(_friction(xc, vc, jnp.zeros((4, 2)), dt, jnp.asarray(mu), WALL_CFG))
    np.testing.assert_allclose(
        dvc[0], [-mu * 20.0 * 1.0, 0.0] if mu * 20 < 3 else [-3.0, 0.0], rtol=1e-5
    )


def test_sliding_stops_at_coulomb_distance():
    g, mu, v0, dt = 9.81, 0.5, 1.0, 1e-4
    steps = int(1.3 * v0 / (mu * g) / dt)

    @jax.jit
    def run(x, v):
        wall_acc = jnp.asarray([[0.0, g]] * 4)

        def body(c, _):
            x, v = c
            v = v + _friction(x, v, wall_acc, dt, jnp.asarray(mu), WALL_CFG)
            return (x + dt * v, v), None

        return jax.lax.scan(body, (x, v), None, length=steps)[0]

    x, v = run(jnp.asarray([[0.1, 0.004]] * 4), jnp.asarray([[v0, 0.0]] * 4))
    assert float(v[0, 0]) == 0.0
    np.testing.assert_allclose(float(x[0, 0]) - 0.1, v0**2 / (2 * mu * g), rtol=2e-3)


# ---------------------------------------------------------------------------------------------
# (10) the sand stage
# ---------------------------------------------------------------------------------------------

STAGE_CFG = box_config(
    dim=2,
    upper=2.0,
    capacity=100,
    spacing=0.05,
    support=0.1,
    dt=2e-4,
    neighbors=NeighborConfig(capacity=24, cell_capacity=24),
)


def stage_block(v_fn, y0=0.5, rho_fn=None):
    cfg = STAGE_CFG
    x = lattice((10, 8), cfg.spacing, origin=0.0) + np.array([0.5, y0])
    v = v_fn(x)
    s, nbr = make_state(x, cfg, v=v)
    n = len(x)
    rho = np.full(cfg.capacity, 1600.0)
    top = x[:, 1].max()
    rho[:n] = (
        1600.0 * (1.001 + 0.002 * (top - x[:, 1]) / (top - y0)) if rho_fn is None else rho_fn(x)
    )
    return s, nbr, jnp.asarray(rho, jnp.float32), n


def test_stage_block_at_rest_is_one_rigid_cluster():
    """A block at rest in free fall: gravity alone makes v* uniform, D* = 0, so with cohesion the
    block is one rigid cluster (eq. 10 at rest: m = sin φ p̄ + c > 0); either way it falls freely."""
    n_sand = 80
    s, nbr, rho, n = stage_block(
        lambda x: np.zeros_like(x), rho_fn=lambda x: np.full(n_sand, 1600.0)
    )
    force = jnp.zeros((STAGE_CFG.capacity, 2)).at[:n, 1].set(-9.81 * s.mass[:n])
    for coh, n_rigid in ((20.0, n), (0.0, 0)):  # no pressure, no cohesion: no strength either
        p = make_params(sand=dict(friction_angle=np.deg2rad(30.0), cohesion=coh))
        upd, diag = _stage(s, nbr, rho, force, p, STAGE_CFG)
        assert int(diag.n_rigid) == n_rigid and int(diag.n_clusters) == min(n_rigid, 1)
        v = np.asarray(upd.v[:n], np.float64)
        np.testing.assert_allclose(v, np.tile([0.0, -9.81 * STAGE_CFG.dt], (n, 1)), atol=1e-7)


def test_stage_conserves_momentum_hard_mode():
    rng = np.random.default_rng(5)

    def vel(x):  # the left half at rest (rigid), the right half sheared fast (flowing)
        v = np.zeros_like(x)
        right = x[:, 0] > 0.72
        v[right, 0] = 3.0 * np.sin(6.0 * x[right, 1])
        v[right] += rng.normal(size=(right.sum(), 2)) * 0.2
        return v

    s, nbr, rho, n = stage_block(vel)
    p = make_params(sand=dict(friction_angle=np.deg2rad(30.0), cohesion=50.0))
    upd, diag = _stage(s, nbr, rho, jnp.zeros((STAGE_CFG.capacity, 2)), p, STAGE_CFG)
    assert 0 < int(diag.n_rigid) < n and int(diag.n_clusters) >= 1
    m = np.asarray(s.mass, np.float64)[:, None]
    p0 = (m * np.asarray(s.v, np.float64)).sum(0)
    p1 = (m * np.asarray(upd.v, np.float64)).sum(0)
    assert np.abs(p1 - p0).max() < 1e-5 * (m * np.abs(np.asarray(s.v))).sum()
    assert np.abs(np.asarray(upd.v) - np.asarray(s.v)).max() > 1e-3  # something happened
    # no recompilation for new parameter values
    size = _stage._cache_size()
    _stage(
        s,
        nbr,
        rho,
        jnp.zeros((STAGE_CFG.capacity, 2)),
        make_params(sand=dict(cohesion=10.0)),
        STAGE_CFG,
    )
    assert _stage._cache_size() == size


def test_stage_gradient_matches_finite_differences():
    with jax.enable_x64(True):
        cfg = STAGE_CFG.replace(backend="jax", sand={"smooth_yield": True})  # float64
        rng = np.random.default_rng(11)

        def vel(x):
            return np.stack([0.05 * np.sin(5.0 * x[:, 1]), 0.01 * np.cos(4.0 * x[:, 0])], -1)

        x = lattice((10, 8), cfg.spacing) + np.array([0.5, 0.5 * cfg.spacing])  # on the floor
        s, nbr = make_state(x, cfg, v=vel(x) + 0.01 * rng.normal(size=x.shape), dtype=jnp.float64)
        n = len(x)
        rho = np.full(cfg.capacity, 1600.0)
        rho[:n] = 1600.0 * (1.0 + 0.004 * rng.uniform(0.2, 1.0, size=n))
        rho = jnp.asarray(rho)
        force = jnp.zeros((cfg.capacity, 2), jnp.float64).at[:n, 1].set(-9.81 * s.mass[:n])
        base = params64(
            sand=dict(friction_angle=np.deg2rad(30.0), cohesion=2500.0, yield_temperature=1000.0)
        )
        u = jnp.asarray(rng.normal(size=(cfg.capacity, 2)))

        def loss(phi, coh):
            upd, diag = sand_step(
                s,
                nbr,
                rho,
                force,
                base._replace(sand=base.sand._replace(friction_angle=phi, cohesion=coh)),
                cfg,
            )
            value = jnp.sum(s.mass[:, None] * upd.v * u) + 1e2 * jnp.sum(upd.x * u)
            return value, (upd.rigid_weight, diag.n_rigid)

        vg = jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))  # one compilation
        phi0, c0 = base.sand.friction_angle, base.sand.cohesion
        (_, (w, n_rigid)), grads = vg(phi0, c0)
        w = np.asarray(w[:n])
        assert 10 < int(n_rigid) < n - 10  # both regimes present
        assert np.sum((w > 0.05) & (w < 0.95)) > 10  # and many weights inside the transition
        assert np.abs(w - 0.5).min() > 1e-3  # no particle sits on the membership switch
        for k, eps in ((0, 1e-5), (1, 1e-2)):
            dp = [phi0, c0]
            dm = [phi0, c0]
            dp[k] = dp[k] + eps
            dm[k] = dm[k] - eps
            (fp, (wp, _)), _ = vg(*dp)
            (fm, (wm, _)), _ = vg(*dm)
            assert np.array_equal(np.asarray(wp) > 0.5, np.asarray(wm) > 0.5)
            fd = (float(fp) - float(fm)) / (2 * eps)
            assert abs(fd * float(dp[k])) > 1e-3, "the loss must depend on the parameter"
            assert abs(float(grads[k]) - fd) <= 0.05 * abs(fd), (k, float(grads[k]), fd)


# ---------------------------------------------------------------------------------------------
# (11) the full step: sand–water coupling
# ---------------------------------------------------------------------------------------------


def test_sand_water_interface_conserves_momentum_through_the_step():
    """A water blob thrown at a sand block, no gravity, walls far away: the pair forces between
    the two (``water_force_on_sand`` is the reaction to what ``water.water_acceleration`` applies
    from sand) conserve the total momentum, and the sand is pushed."""
    dx = 0.02
    cfg = box_config(
        dim=2,
        upper=2.0,
        capacity=200,
        spacing=dx,
        support=3 * dx,
        dt=2e-4,
        neighbors=NeighborConfig(capacity=48, cell_capacity=32, skin=0.3 * dx),
    )
    xs = lattice((8, 8), dx, origin=0.0) + np.array([1.0, 1.0])
    xw = lattice((6, 8), dx, origin=0.0) + np.array([1.0 - 6 * dx - 0.5 * dx, 1.0])
    x = np.concatenate([xs, xw])
    kind = np.array([SAND] * len(xs) + [WATER] * len(xw))
    v = np.zeros_like(x)
    v[len(xs) :, 0] = 1.5  # the water moves into the sand
    mass = np.where(kind == SAND, 1600.0, 1000.0) * dx**2
    s, _ = make_state(x, cfg, kind=kind, v=v, mass=mass)
    p = make_params(
        gravity=0.0,
        sound_speed=20.0,
        water=dict(artificial_viscosity=0.1, viscosity=0.01),
        sand=dict(friction_angle=np.deg2rad(30.0)),
    )
    s, nbrs, _ = ro.initialize_jit(s, p, cfg)
    s1, _, diag = ro.advance_jit(s, nbrs, p, cfg, 300)
    assert raised(diag) == 0
    m = np.asarray(s.mass, np.float64)[:, None]
    p0 = (m * np.asarray(s.v, np.float64)).sum(0)
    p1 = (m * np.asarray(s1.v, np.float64)).sum(0)
    assert np.abs(p1 - p0).max() < 1e-4 * np.abs(p0).max()
    sand_rows = np.asarray(s.kind) == SAND
    p_sand = (m[sand_rows] * np.asarray(s1.v, np.float64)[sand_rows]).sum(0)
    assert p_sand[0] > 0.05 * p0[0]  # momentum went into the sand


def test_sliding_margin_is_the_infinite_slope_criterion():
    """On a slope of angle β at rest the support holds g cos β along the normal and leaves g sin β
    along the slope: the margin changes sign at β = φ, and cohesion c adds c to it."""
    g = 9.81
    phi = np.deg2rad(30.0)
    for beta_deg, sign in ((28.0, 1.0), (32.0, -1.0)):
        beta = np.deg2rad(beta_deg)
        normal = jnp.array([[-np.sin(beta), np.cos(beta)]])  # outward normal of the slope
        support = g * np.cos(beta) * normal
        a_rel = support + jnp.array([[0.0, -g]])  # gravity plus the support, cluster at rest
        rho = jnp.array([1600.0])
        m = law.sliding_margin(a_rel, support, rho, 0.005, phi, 0.0)
        want = 1600.0 * 0.005 * g * (np.tan(phi) * np.cos(beta) - np.sin(beta))
        np.testing.assert_allclose(np.asarray(m), [want], rtol=1e-4)
        assert np.sign(float(m[0])) == sign
        m_c = law.sliding_margin(a_rel, support, rho, 0.005, phi, 25.0)
        np.testing.assert_allclose(np.asarray(m_c - m), [25.0], rtol=1e-4)
