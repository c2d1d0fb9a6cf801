"""The two backends against each other, term by term: the compiled loops (Config.backend =
"numba") and the JAX loops give the same neighbor lists, wall images, sums and gradients."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsand import backends
from jaxsand import rollout as ro
from jaxsand.backends import PassInputs, PassLists, Term
from jaxsand.boundary import walls
from jaxsand.core.params import Config, NeighborConfig, make_params
from jaxsand.core.state import SAND, WATER, empty_state
from jaxsand.physics import porous, water
from jaxsand.physics.sand import elastoplastic as ep
from jaxsand.physics.sand import stage as sand_stage
from jaxsand.sph import neighbors, operators
from jaxsand.sph.pairs import pair_pass


def _case(dim: int, uniform: bool, seed: int = 0):
    """A jittered block of water and a little sand in a box, free slots scattered, every particle
    moving; supports unequal unless ``uniform``. Returns (state, nbr, cfg of "numba")."""
    rng = np.random.default_rng(seed)
    dx = 0.05
    side = (14, 9) if dim == 2 else (8, 6, 5)
    grid = np.stack(np.meshgrid(*[np.arange(n) for n in side], indexing="ij"), -1)
    x = (grid.reshape(-1, dim) + 0.5) * dx + rng.normal(0, 0.08 * dx, (grid.size // dim, dim))
    n = len(x)
    cap = n + 40
    slots = rng.permutation(cap)[:n]
    support = 2.0 * dx
    skin = 0.3 * dx if uniform else 0.3 * dx + 0.3 * support
    cfg = Config(
        dim=dim,
        capacity=cap,
        spacing=dx,
        support=support,
        dt=1e-4,
        lower=(0.0,) * dim,
        upper=tuple(float(a) for a in np.array(side) * dx + dx),
        uniform_support=uniform,
        backend="numba",
        neighbors=NeighborConfig(capacity=80, cell_capacity=40, skin=skin),
    )
    h = support * (1.0 if uniform else 1.0 + 0.3 * rng.uniform(-1.0, 1.0, n))
    s = empty_state(cap, dim)
    kind = np.where(rng.uniform(size=n) < 0.2, SAND, WATER)
    s = s._replace(
        x=s.x.at[slots].set(jnp.asarray(x, jnp.float32)),
        v=s.v.at[slots].set(jnp.asarray(rng.normal(0, 0.3, (n, dim)), jnp.float32)),
        kind=s.kind.at[slots].set(jnp.asarray(kind, jnp.int32)),
        mass=s.mass.at[slots].set(
            jnp.asarray(1000.0 * dx**dim * rng.uniform(0.9, 1.1, n), s.mass.dtype)
        ),
        h=s.h.at[slots].set(jnp.asarray(h, jnp.float32)),
    )
    nbr = neighbors.build(s.x, s.alive, cfg.replace(backend="jax")).nbr
    return s, nbr, cfg


CASES = [(2, True), (2, False), (3, True), (3, False)]
PARAMS = make_params(water=dict(viscosity=0.05, surface_tension=0.5, artificial_viscosity=0.1))


@pytest.mark.parametrize("dim,uniform", CASES)
def test_lists_and_images_equal_the_jax_code(dim, uniform):
    s, _, cfg = _case(dim, uniform, seed=dim)
    jax_cfg = cfg.replace(backend="jax")
    got = neighbors.build(s.x, s.alive, cfg)
    want = neighbors.build(s.x, s.alive, jax_cfg)
    np.testing.assert_array_equal(np.asarray(got.nbr), np.asarray(want.nbr))  # order too
    assert int(got.max_neighbors) == int(want.max_neighbors) > 0
    assert int(got.max_occupancy) == int(want.max_occupancy)
    for rows in (None, 7):  # enough rows, and an overflow that must report the rows needed
        got = water.wall_images(s, cfg.replace(neighbors={"wall_capacity": rows}))
        want = water.wall_images(s, jax_cfg.replace(neighbors={"wall_capacity": rows}))
        for a, b in zip(got, want, strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert int(got.needed) > 7


def _coefficients(**only):
    """The water coefficients with every traced constant zero except ``only``."""
    base = water.coefficients(PARAMS, Config(2, 1, 0.05, 0.1, 1e-4, (0.0, 0.0), (1.0, 1.0)))
    keep = {"m_ref", "gravity", "rho0"} | set(only)
    return base._replace(**{f: jnp.float32(0.0) for f in base._fields if f not in keep}, **only)


# Each pair term on its own: (name, term, loop, vector, pressure on, coefficients).
TERMS = [
    ("density", water.density_term, "neighbors", False, False, None),
    ("density of the images", water.image_density_term, "images", False, False, None),
    ("pressure (eq. 4)", water.water_pair_term, "neighbors", True, True, _coefficients()),
    ("viscosity (eq. 5)", water.water_pair_term, "neighbors", True, False,
     _coefficients(viscosity=jnp.float32(0.05))),
    ("artificial viscosity", water.water_pair_term, "neighbors", True, False,
     _coefficients(artificial_viscosity=jnp.float32(0.1), sound_speed=jnp.float32(30.0))),
    ("surface tension", water.water_pair_term, "neighbors", True, False,
     _coefficients(surface_tension=jnp.float32(0.5))),
    ("pressure of the images", water.image_pressure_term, "images", True, True,
     _coefficients()),
    ("wall viscosity", walls.wall_viscosity_term, "walls", True, False,
     _coefficients(artificial_viscosity=jnp.float32(0.1), sound_speed=jnp.float32(30.0))),
]  # fmt: skip


def _term_pass(term, loop, vector, pressure_on, coef, s, nbr, cfg):
    """(f(x, v, rho, p) of the one-term pass, its inputs)."""
    one = pair_pass(Term(loop, term, vector=vector, include_self=(term is water.density_term)))
    images = water.wall_images(s, cfg)
    lists = PassLists(nbr, images, walls.wall_geometry(cfg))
    rng = np.random.default_rng(7)
    rho = jnp.asarray(1000.0 * rng.uniform(0.98, 1.05, s.mass.shape), jnp.float32)
    p = jnp.asarray(rng.uniform(0.0, 300.0, s.mass.shape) * pressure_on, jnp.float32)
    h = water.safe_support(s)

    def f(x, v, rho, p, c):
        if coef is None:
            inputs = PassInputs(x, None, h, water.DensitySide(s.mass), ())
        else:
            inputs = PassInputs(x, v, h, water.water_side(h, rho, p, s.mass), coef)
        return one(inputs, lists, c)

    return f, (s.x, s.v, rho, p)


@pytest.mark.parametrize("dim,uniform", [(2, False), (3, True)])
@pytest.mark.parametrize("name,term,loop,vector,pressure_on,coef", TERMS, ids=[t[0] for t in TERMS])
def test_each_term_has_the_same_value_and_gradient_on_both_backends(
    dim, uniform, name, term, loop, vector, pressure_on, coef
):
    s, nbr, cfg = _case(dim, uniform, seed=10 + dim)
    f, args = _term_pass(term, loop, vector, pressure_on, coef, s, nbr, cfg)
    jax_cfg = cfg.replace(backend="jax")
    got, want = f(*args, cfg), f(*args, jax_cfg)
    scale = float(jnp.max(jnp.abs(want)))
    assert scale > 0.0, name
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=2e-6 * scale)
    u = jnp.asarray(np.random.default_rng(1).normal(size=want.shape), jnp.float32)

    def loss(x, v, rho, p, c):
        return jnp.sum(f(x, v, rho, p, c) * u)

    grad = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)), static_argnums=4)
    for g, w in zip(grad(*args, cfg), grad(*args, jax_cfg), strict=True):
        w_scale = float(jnp.max(jnp.abs(w)))
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), atol=1e-4 * w_scale + 1e-30)


def test_rollout_vmaps_over_parameters_and_matches_the_jax_code():
    s, _, cfg = _case(2, True, seed=3)
    s, nbrs, _ = ro.initialize(s, PARAMS, cfg.replace(backend="jax"))

    def final_speed(mu, c):
        p = PARAMS._replace(water=PARAMS.water._replace(viscosity=mu))
        out, _, _ = ro.advance(s, nbrs, p, c, 10)
        return jnp.sum(out.v**2)

    mus = jnp.array([0.01, 0.05, 0.1, 0.2], jnp.float32)
    run = jax.jit(jax.vmap(final_speed, in_axes=(0, None)), static_argnums=1)
    got = np.asarray(run(mus, cfg))
    want = np.asarray(run(mus, cfg.replace(backend="jax")))
    np.testing.assert_allclose(got, want, rtol=1e-4)
    assert np.all(np.diff(got) < 0)  # more viscosity, less motion: the batch is not one value


def test_float64_falls_back_to_the_jax_code_with_a_warning():
    with jax.enable_x64(True):
        s, nbr, cfg = _case(2, True, seed=4)
        s = jax.tree.map(lambda a: a.astype(jnp.float64) if a.dtype == jnp.float32 else a, s)
        params = jax.tree.map(lambda a: a.astype(jnp.float64), PARAMS)
        backends._warn.cache_clear()
        with pytest.warns(UserWarning, match="falls back to 'jax'.*float64"):
            assert backends.resolve(cfg).backend == "jax"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            images = water.wall_images(s, cfg)
            rho = water.density(s, nbr, images, params, cfg)
            rho_j = water.density(s, nbr, images, params, cfg.replace(backend="jax"))
        assert rho.dtype == jnp.float64 and images.wall.dtype == jnp.float64
        np.testing.assert_array_equal(np.asarray(rho), np.asarray(rho_j))


def test_jax_only_gives_value_and_gradient_from_the_same_arithmetic():
    """Under jax_only value_and_grad computes the value and the gradient in one JAX program, and
    the value is the forward run's (to XLA's rounding: it compiles the forward part of a gradient
    program with other fusions); the "numba" forward run (the compiled loops' values) differs by
    rounding alone. The gradient matches a central difference."""
    s, _, cfg = _case(2, True, seed=5)
    s, nbrs, _ = ro.initialize(s, PARAMS, backends.jax_only(cfg))

    def energy(mu, c):
        p = PARAMS._replace(water=PARAMS.water._replace(viscosity=mu))
        out, _, _ = ro.advance(s, nbrs, p, c, 5)
        return jnp.sum(out.mass * jnp.sum(out.v**2, axis=-1))

    mu = PARAMS.water.viscosity
    one = backends.jax_only(cfg)
    forward = jax.jit(energy, static_argnums=1)
    value, grad = jax.jit(jax.value_and_grad(energy), static_argnums=1)(mu, one)
    assert abs(float(forward(mu, one)) - float(value)) <= 1e-6 * abs(float(value))
    assert abs(float(forward(mu, cfg)) - float(value)) <= 1e-5 * abs(float(value))
    eps = 0.02
    fd = (float(forward(mu + eps, one)) - float(forward(mu - eps, one))) / (2 * eps)
    assert float(grad) < 0 and abs(float(grad) - fd) <= 0.05 * abs(fd), (float(grad), fd)


@pytest.mark.parametrize("name,term,loop,vector,pressure_on,coef", TERMS, ids=[t[0] for t in TERMS])
def test_the_jax_loops_over_slots_and_dense_give_the_same_value_and_gradient(
    name, term, loop, vector, pressure_on, coef
):
    """Config.pair_sum "scan" (a loop over neighbor slots) and "dense" (all slots at once, what
    ``jax_only`` and the compiled passes' gradients use) sum the same pair terms in another
    order: the same value and gradient, to rounding."""
    s, nbr, cfg = _case(2, False, seed=12)
    f, args = _term_pass(term, loop, vector, pressure_on, coef, s, nbr, cfg)
    scan = cfg.replace(backend="jax", pair_sum="scan")
    dense = cfg.replace(backend="jax", pair_sum="dense")
    assert backends.jax_only(cfg).pair_sum == "dense"
    want, got = f(*args, scan), f(*args, dense)
    scale = float(jnp.max(jnp.abs(want)))
    assert scale > 0.0, name
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=2e-6 * scale)
    u = jnp.asarray(np.random.default_rng(2).normal(size=want.shape), jnp.float32)
    grad = jax.jit(
        jax.grad(lambda x, v, rho, p, c: jnp.sum(f(x, v, rho, p, c) * u), argnums=(0, 1, 2, 3)),
        static_argnums=4,
    )
    for g, w in zip(grad(*args, dense), grad(*args, scan), strict=True):
        w_scale = float(jnp.max(jnp.abs(w)))
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), atol=1e-5 * w_scale + 1e-30)


def _random_side(cls, n: int, rng):
    """A side NamedTuple of ``cls`` with random [C] fields: velocities and tensor components about
    zero, the rest (masses, volumes, 1/ρ, potentials) positive."""

    def field(name):
        if name[0] in "vf" and name[1:].isdigit() or name.startswith("a_") or name == "pot":
            return rng.normal(0.0, 1.0, n)
        return rng.uniform(0.5, 1.5, n)

    return cls(*[jnp.asarray(field(name), jnp.float32) for name in cls._fields])


# Each tensor term (the component form) on its own: (name, term, loop, width, side, coefficients).
TENSOR_TERMS = [
    ("corrected gradient", operators.gradient_term, "neighbors", operators.GRADIENT_WIDTH,
     operators.GradientSide, ()),
    ("corrected gradient of the images", operators.image_gradient_term, "images",
     operators.GRADIENT_WIDTH, operators.GradientSide, ()),
    ("symmetric divergence", operators.divergence_term, "neighbors", 3,
     operators.DivergenceSide, ()),
    ("sand momentum (MODEL 3.3b)", ep.stress_term, "neighbors", 3, ep.StressSide,
     ep.StressCoefficients(jnp.float32(0.5), jnp.float32(30.0), jnp.float32(9.81))),
    ("sand momentum of the images", ep.image_stress_term, "images", 3, ep.StressSide,
     ep.StressCoefficients(jnp.float32(0.5), jnp.float32(30.0), jnp.float32(9.81))),
    ("sand pressure and confining pressure", sand_stage.pressure_term, "neighbors", 5,
     sand_stage.ConfiningSide, ()),
    ("porous flow (eqs. 28-29)", porous.porous_flow_term, "neighbors", 3, porous.PorousSide,
     porous.PorousCoefficients(jnp.float32(2.0), jnp.float32(3.0))),
]  # fmt: skip


@pytest.mark.parametrize("dim,uniform", [(2, False), (3, True)])
@pytest.mark.parametrize(
    "name,term,loop,width,side_cls,coef", TENSOR_TERMS, ids=[t[0] for t in TENSOR_TERMS]
)
def test_each_tensor_term_has_the_same_value_and_gradient_on_both_backends(
    dim, uniform, name, term, loop, width, side_cls, coef
):
    s, nbr, cfg = _case(dim, uniform, seed=20 + dim)
    one = pair_pass(Term(loop, term, width=width))
    lists = PassLists(nbr, water.wall_images(s, cfg))
    side = _random_side(side_cls, s.capacity, np.random.default_rng(8))
    h = water.safe_support(s)

    def f(x, side, c, rows=None):
        return one(PassInputs(x, None, h, side, coef), lists._replace(rows=rows), c)

    jax_cfg = cfg.replace(backend="jax")
    got, want = f(s.x, side, cfg), f(s.x, side, jax_cfg)
    assert got.shape == want.shape == (s.capacity, width)
    scale = float(jnp.max(jnp.abs(want)))
    assert scale > 0.0, name
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=2e-6 * scale)
    # asked for some rows only, both backends give those rows' sums and zero elsewhere
    rows = jnp.asarray(np.random.default_rng(3).uniform(size=s.capacity) < 0.4)
    masked = np.where(np.asarray(rows)[:, None], np.asarray(want), 0.0)
    for c in (cfg, jax_cfg):
        np.testing.assert_allclose(np.asarray(f(s.x, side, c, rows)), masked, atol=2e-6 * scale)
    u = jnp.asarray(np.random.default_rng(1).normal(size=want.shape), jnp.float32)

    def loss(x, side, c):
        return jnp.sum(f(x, side, c) * u)

    grad = jax.jit(jax.grad(loss, argnums=(0, 1)), static_argnums=2)
    got_g, want_g = grad(s.x, side, cfg), grad(s.x, side, jax_cfg)
    for g, w in zip(jax.tree.leaves(got_g), jax.tree.leaves(want_g), strict=True):
        w_scale = float(jnp.max(jnp.abs(w)))
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), atol=1e-4 * w_scale + 1e-30)


def test_a_callback_gets_every_argument_back_as_it_was_passed():
    """``compiled.callback`` joins the leaves of its arguments and result into one buffer per dtype
    (a large array as it is): the host sees every array with its shape, dtype and values, the
    caller gets the result's, under jit and vmap; a result unlike the declared one is an error."""
    from jaxsand.backends.compiled import _ALONE, callback

    rng = np.random.default_rng(3)
    args = (
        {"x": jnp.asarray(rng.normal(size=(5, 2)), jnp.float32), "s": jnp.float32(2.5)},
        (jnp.arange(7, dtype=jnp.int32), jnp.asarray([True, False, True])),
        jnp.asarray(rng.normal(size=_ALONE + 1), jnp.float32),  # passed alone
    )
    seen = {}

    def host(a, b, big):
        seen.update(x=a["x"], s=a["s"], i=b[0], m=b[1], big=big)
        return a["x"].sum(1) * a["s"], (b[0][::-1] + 1, ~b[1], big[:3])

    out_shape = (
        jax.ShapeDtypeStruct((5,), jnp.float32),
        (
            jax.ShapeDtypeStruct((7,), jnp.int32),
            jax.ShapeDtypeStruct((3,), jnp.bool_),
            jax.ShapeDtypeStruct((3,), jnp.float32),
        ),
    )
    got = jax.jit(lambda *a: callback(host, out_shape, *a))(*args)
    for k, want in zip(["s", "x", "i", "m", "big"], jax.tree.leaves(args), strict=True):
        assert seen[k].shape == want.shape and seen[k].dtype == want.dtype, k
        np.testing.assert_array_equal(seen[k], np.asarray(want))
    np.testing.assert_allclose(got[0], np.asarray(args[0]["x"]).sum(1) * 2.5, rtol=1e-6)
    np.testing.assert_array_equal(got[1][0], np.arange(7)[::-1] + 1)
    np.testing.assert_array_equal(got[1][1], [False, True, False])
    np.testing.assert_array_equal(got[1][2], np.asarray(args[2])[:3])
    wrong = (jax.ShapeDtypeStruct((5,), jnp.int32), out_shape[1])  # the host gives float32
    with pytest.raises(Exception, match="returned float32"):
        jax.block_until_ready(jax.jit(lambda *a: callback(host, wrong, *a))(*args))
    batch = jnp.asarray([1.0, 2.0, 3.0], jnp.float32)
    batched = jax.vmap(lambda c: callback(host, out_shape, {**args[0], "s": c}, *args[1:])[0])
    np.testing.assert_allclose(
        batched(batch), np.asarray(args[0]["x"]).sum(1)[None] * np.asarray(batch)[:, None],
        rtol=1e-6,
    )  # fmt: skip


def test_a_loop_on_one_thread_gives_the_sums_of_all_threads(monkeypatch):
    """Below SERIAL_ROWS wanted rows a loop runs on one thread (``compiled.threads``); the sums
    are the same bit for bit however the rows are split among threads."""
    from jaxsand.backends import compiled

    s, nbr, cfg = _case(2, False)
    assert compiled.threads(10) == 1
    f, inputs = _term_pass(*TERMS[2][1:], s, nbr, cfg)
    serial = np.asarray(jax.jit(f, static_argnums=4)(*inputs, cfg))
    monkeypatch.setattr(compiled, "SERIAL_ROWS", 0)
    parallel = np.asarray(jax.jit(f, static_argnums=4)(*inputs, cfg))
    np.testing.assert_array_equal(serial, parallel)
    assert np.abs(serial).max() > 0


def test_the_steps_with_and_without_the_presence_conds_are_the_same():
    """``jax_only`` runs the stages of the materials its switches name without a cond on their
    presence (Config.skip_absent False, for the cost of reverse mode through a cond); with water
    and sand both present, its steps are those with the conds (its gradient is checked against
    a central difference in ``test_jax_only_gives_value_and_gradient_from_the_same_arithmetic``)."""
    s, _, cfg = _case(2, True, seed=6)
    one = backends.jax_only(cfg)
    assert one.skip_absent is False
    s, nbrs, _ = ro.initialize(s, PARAMS, one)
    ends = [ro.advance_jit(s, nbrs, PARAMS, c, 5)[0] for c in (one, one.replace(skip_absent=True))]
    moved = float(jnp.max(jnp.abs(ends[0].x - s.x)))
    assert moved > 0.0
    for field in ("x", "v", "rho"):
        a, b = (np.asarray(getattr(e, field)) for e in ends)
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7 * float(np.max(np.abs(b))))
