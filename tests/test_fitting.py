"""The calibration layer's pieces: parameter transforms, targets from CSV and from runs, the fit's
problem, ``calibrate`` on a function with a known minimum, and ``sweep`` (vmapped batches equal
single runs; sharded over four host devices equal unsharded)."""

from __future__ import annotations

import functools
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from fitting import parameters as fp
from fitting.calibrate import calibrate, gauss_newton, gauss_newton_std
from fitting.sweep import grid, parse_range, sweep
from fitting.targets import Target, from_csv, smooth_measured, write_csv


@pytest.mark.parametrize("name, value", [("friction_angle", 33.0), ("cohesion", 250.0)])
def test_transforms_round_trip_and_stay_in_range(name, value):
    t = fp.PARAMETERS[name].transform
    assert float(t.forward(t.inverse(value))) == pytest.approx(value, rel=1e-5)
    far = np.asarray(t.forward(jnp.asarray([-40.0, 40.0])))
    assert np.all(far > 0.0)
    if name == "friction_angle":
        assert np.all((far >= t.lower) & (far <= t.upper))


def test_parameter_sets_the_leaf_in_its_units():
    p = fp.PARAMETERS["friction_angle"]
    from jaxsand.core.params import leaf, make_params

    params = p.set(make_params(), 40.0)
    assert float(leaf(params, "sand.friction_angle")) == pytest.approx(np.radians(40.0))
    assert p.value(params) == pytest.approx(40.0, rel=1e-6)


def test_smoothing_a_measured_step_matches_the_gaussian_integral():
    """A measured block h = H on [0, L] smoothed by G_w is H (Φ((L−b)/w) − Φ(−b/w))."""
    from scipy.stats import norm

    x = np.linspace(0.0, 0.2, 2001)
    h = np.where(x <= 0.1, 0.05, 0.0)
    bins = np.linspace(0.0, 0.2, 41)
    got = smooth_measured(x, h, bins, 0.01)
    want = 0.05 * (norm.cdf((0.1 - bins) / 0.01) - norm.cdf(-bins / 0.01))
    np.testing.assert_allclose(got, want, atol=2e-4)


def test_csv_round_trip(tmp_path):
    x = np.linspace(0.0, 0.3, 61)
    heights = np.stack([[np.maximum(0.1 - x, 0.0), np.maximum(0.08 - 0.5 * x, 0.0)]])
    path = tmp_path / "p.csv"
    write_csv(path, ("sand",), [0.1, 0.2], x, heights, source="synthetic")
    assert path.read_text().startswith("# synthetic")
    bins = np.linspace(0.0, 0.3, 31)
    target = from_csv(path, bins, 0.01)
    assert isinstance(target, Target) and target.materials == ("sand",)
    np.testing.assert_allclose(target.times, [0.1, 0.2])
    np.testing.assert_allclose(target.profiles[0, 0], smooth_measured(x, heights[0, 0], bins, 0.01))


def test_calibrate_finds_a_known_minimum_with_adam_and_gauss_newton():
    """Residuals r = (v − v*)·s with v* = (31°, 120 Pa): Adam (default) gets within 0.3° and
    3 %, Gauss–Newton within 1e-3 relative in a few steps; both report a finite std."""
    params = fp.lookup("friction_angle,cohesion")
    true = jnp.asarray([31.0, 120.0])
    scale = jnp.asarray([1.0 / 5.0, 1.0 / 100.0])

    def residual_fn(v):
        return jnp.concatenate([(v - true) * scale, 0.01 * jnp.ones(3)])

    init = {"friction_angle": 24.0, "cohesion": 70.0}
    adam = calibrate(residual_fn, params, init, max_steps=150, patience=20, progress=False)
    assert abs(adam.values["friction_angle"] - 31.0) < 0.3, adam.values
    assert abs(adam.values["cohesion"] / 120.0 - 1.0) < 0.03, adam.values
    for gradient in ("forward", "secant"):
        gn = calibrate(residual_fn, params, init, optimizer=gauss_newton(), max_steps=30,
                       gradient=gradient, progress=False)  # fmt: skip
        assert abs(gn.values["friction_angle"] - 31.0) < 0.03 and gn.steps < 30, (gradient, gn)
        assert all(np.isfinite(list(gn.std.values())))


def test_calibrate_skips_non_finite_steps():
    params = fp.lookup("cohesion")
    calls = []

    def residual_fn(v):
        calls.append(1)
        return jnp.where(v[0] > 150.0, jnp.nan, v - 200.0) / 100.0

    sgd = optax.apply_if_finite(optax.sgd(2.0), 20)
    out = calibrate(residual_fn, params, {"cohesion": 100.0}, max_steps=12, optimizer=sgd,
                    progress=False)  # fmt: skip
    assert out.skipped > 0 and np.isfinite(out.values["cohesion"])
    assert out.values["cohesion"] <= 150.0


def test_calibrate_diagnoses_a_non_finite_step_before_skipping_it():
    """``diagnose`` gets the values of every step whose loss is not finite, and what it raises
    stops the fit."""
    params = fp.lookup("cohesion")
    seen = []

    def residual_fn(v):
        return jnp.where(v[0] > 150.0, jnp.nan, v - 200.0) / 100.0

    sgd = optax.apply_if_finite(optax.sgd(2.0), 20)
    out = calibrate(residual_fn, params, {"cohesion": 100.0}, max_steps=12, optimizer=sgd,
                    progress=False, diagnose=seen.append)  # fmt: skip
    assert len(seen) == out.skipped > 0 and all(v["cohesion"] > 150.0 for v in seen)

    def stop(values):
        raise RuntimeError(f"the run at {values['cohesion']:.0f} Pa raised a flag")

    with pytest.raises(RuntimeError, match="raised a flag"):
        calibrate(residual_fn, params, {"cohesion": 100.0}, max_steps=12, optimizer=sgd,
                  progress=False, diagnose=stop)  # fmt: skip


def test_poisoned_frames_are_nan_where_a_flag_was_raised_and_exact_where_not():
    """``fitting.runs.poisoned``: a run that raised a flag has NaN float fields and NaN
    derivatives (forward and reverse), its integer fields kept; one that did not is itself,
    bit for bit, derivative included."""
    from fitting.runs import poisoned
    from jaxsand.core.state import Frame

    def frame(a):
        x = jnp.stack([a * jnp.arange(3.0), jnp.ones(3)], axis=1)
        return Frame(x, 2.0 * x, jnp.arange(3), a * jnp.ones(3), jnp.zeros(3), jnp.zeros(3))

    a = jnp.float32(0.7)
    clean = poisoned(frame(a), jnp.bool_(False))
    for got, want in zip(clean, frame(a), strict=True):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    bad = poisoned(frame(a), jnp.bool_(True))
    assert all(np.all(np.isnan(np.asarray(f))) for f in (bad.x, bad.v, bad.mass))
    np.testing.assert_array_equal(np.asarray(bad.kind), np.arange(3))
    for raised, finite in ((False, True), (True, False)):
        loss = lambda a, r=raised: jnp.sum(poisoned(frame(a), jnp.bool_(r)).x ** 2)  # noqa: E731
        grad = float(jax.grad(loss)(a))
        tangent = float(jax.jvp(loss, (a,), (jnp.float32(1.0),))[1])
        assert np.isfinite(grad) == np.isfinite(tangent) == finite
        if finite:
            assert grad == pytest.approx(float(jax.grad(lambda a: jnp.sum(frame(a).x ** 2))(a)))


def test_gauss_newton_std_of_a_linear_model():
    """For r = a·v − y with noise of variance σ² on n points, std(v) = σ / (|a| √n)."""
    rng = np.random.default_rng(0)
    n, a, sigma = 400, 2.0, 0.1
    y = jnp.asarray(a * 3.0 + sigma * rng.standard_normal(n), jnp.float32)
    v = 3.0
    std = gauss_newton_std(np.full((n, 1), a), a * v - np.asarray(y))
    assert std[0] == pytest.approx(sigma / (a * np.sqrt(n)), rel=0.1)


def test_calibrate_std_of_parameters_on_scales_a_billion_apart():
    """A linear model of c [Pa] and κ [m²] with noise σ on n points each, r = (c − c*)/10 and
    (κ − κ*)/1e-10 plus noise: the fit's std is σ·10/√n for c and σ·1e-10/√n for κ, both (the
    Jacobian's columns differ by 1e10 in the values; the std is computed where they do not)."""
    rng = np.random.default_rng(1)
    n, sigma = 200, 0.05
    noise = jnp.asarray(sigma * rng.standard_normal((2, n)), jnp.float32)
    params = fp.lookup("cohesion,permeability")

    def residual_fn(v):
        return jnp.concatenate([(v[0] - 90.0) / 10.0 + noise[0], (v[1] - 2e-9) / 1e-10 + noise[1]])

    fit = calibrate(residual_fn, params, {"cohesion": 60.0, "permeability": 5e-9}, progress=False,
                    optimizer=gauss_newton(), max_steps=30, patience=30)  # fmt: skip
    assert fit.values["cohesion"] == pytest.approx(90.0, abs=0.3)
    assert fit.std["cohesion"] == pytest.approx(sigma * 10.0 / np.sqrt(n), rel=0.15)
    assert fit.std["permeability"] == pytest.approx(sigma * 1e-10 / np.sqrt(n), rel=0.15)


@pytest.mark.parametrize("misfit", [0.0, 0.05])
def test_calibrate_std_adds_the_scatter_of_replicate_runs(misfit):
    """r = (c − 90)/10 plus a misfit of σ_m on n points; K = 64 replicate runs scatter by σ = 0.05
    per point. The scatter of their linear-model minima is σ·10/√n, and the std adds it to the
    misfit's: √(σ_m² + σ²)·10/√n. With no misfit (a target the model meets exactly) the std is
    the scatter's alone, not ~0."""
    rng = np.random.default_rng(2)
    n, k, sigma = 400, 64, 0.05
    off = jnp.asarray(misfit * rng.standard_normal(n), jnp.float32)
    scatter = jnp.asarray(sigma * rng.standard_normal((k, n)), jnp.float32)

    def residual_fn(v):
        return (v[0] - 90.0) / 10.0 + off

    fit = calibrate(residual_fn, fp.lookup("cohesion"), {"cohesion": 60.0}, progress=False,
                    optimizer=gauss_newton(), max_steps=30, patience=30,
                    replicates=lambda v: residual_fn(v)[None, :] + scatter)  # fmt: skip
    assert fit.values["cohesion"] == pytest.approx(90.0, abs=0.3)
    assert fit.std_starts["cohesion"] == pytest.approx(sigma * 10.0 / np.sqrt(n), rel=0.2)
    want = np.hypot(misfit, sigma) * 10.0 / np.sqrt(n)
    assert fit.std["cohesion"] == pytest.approx(want, rel=0.2)


def test_parse_range_and_grid():
    name, values = parse_range("cohesion=0:500:3")
    assert name == "cohesion" and list(values) == [0.0, 250.0, 500.0]
    g = grid({"a": [1.0, 2.0], "b": [5.0, 6.0, 7.0]})
    assert list(g["a"]) == [1, 1, 1, 2, 2, 2] and list(g["b"]) == [5, 6, 7, 5, 6, 7]


def _model(v):
    """A small nonlinear function of a parameter set, like a run's measures."""
    return {"a": jnp.sin(v[0]) * v[1], "b": jnp.cumsum(v) ** 2}


@pytest.mark.parametrize("batch", ["vmap", "map"])
def test_sweep_equals_single_calls_in_chunks(batch):
    values = np.random.default_rng(1).uniform(0.0, 2.0, (7, 2))
    out = sweep(_model, values, chunk=3, batch=batch)
    single = [jax.jit(_model)(jnp.asarray(v, jnp.float32)) for v in values]
    np.testing.assert_allclose(out["a"], [s["a"] for s in single], rtol=1e-6)
    np.testing.assert_allclose(out["b"], np.stack([s["b"] for s in single]), rtol=1e-6)


SHARDED = textwrap.dedent(
    """
    import os, sys
    flags = os.environ.get("XLA_FLAGS", "")
    os.environ["XLA_FLAGS"] = flags + " --xla_force_host_platform_device_count=4"
    import jax, numpy as np
    sys.path.insert(0, {tests!r})
    from test_sand_plastic_gradients import small_collapse
    from fitting import parameters as fp
    from fitting.cli import observables
    from fitting.sweep import over_devices, sweep
    assert len(jax.devices()) == 4
    scene = small_collapse(0.0)
    scene = scene._replace(n_frames=1, steps_per_frame=40)
    pars = fp.lookup("friction_angle,cohesion")
    values = np.array([[25.0, 0.0], [30.0, 50.0], [35.0, 100.0], [40.0, 0.0], [28.0, 20.0]])
    fn = lambda v: observables(scene, v, pars)
    plain = sweep(fn, values, devices=jax.devices()[:1], batch="vmap")
    for batch in ("vmap", "map"):
        sharded = sweep(fn, values, batch=batch)
        for k in plain:
            np.testing.assert_allclose(sharded[k], plain[k], rtol=1e-5, atol=1e-7)
    assert np.ptp(plain["centroid_x"]) > 0
    rows = jax.numpy.asarray(values, "float32")
    inside = jax.jit(over_devices(fn))(rows)  # inside a jit, five rows padded to eight
    for k in plain:
        np.testing.assert_allclose(inside[k], plain[k], rtol=1e-5, atol=1e-7)
    print("ok", sorted(plain))
    """
)


def test_sweep_sharded_over_four_host_devices_equals_unsharded():
    """With XLA_FLAGS=--xla_force_host_platform_device_count=4 a sweep of five runs of a small
    collapse (padded to eight, two a device), vmapped or mapped on each device, equals the
    vmapped sweep on one device, and so do the same runs split over the devices inside a jit
    (``over_devices``, as the secant gradients run)."""
    tests = os.path.dirname(__file__)
    proc = subprocess.run([sys.executable, "-c", SHARDED.format(tests=tests)],
                          capture_output=True, text=True, timeout=600)  # fmt: skip
    assert proc.returncode == 0 and "ok" in proc.stdout, proc.stderr[-3000:]


def test_gradient_check_by_forward_and_reverse_mode():
    """``gradient_check`` takes df/dθ by reverse or forward mode, the same number, and says
    which in its table; the central secants of θ³ over δ are 3θ² + δ²; a NaN secant is said to
    be a flagged run; another mode is an error."""
    from fitting.gradient_check import gradient_check

    back = gradient_check(lambda t: t**3, 2.0, [0.1, 0.5], show=False)
    ahead = gradient_check(lambda t: t**3, 2.0, [0.1, 0.5], show=False, mode="forward")
    assert ahead.gradient == pytest.approx(12.0) == back.gradient
    np.testing.assert_allclose(ahead.secants, [12.01, 12.25], rtol=1e-5)
    assert "forward-mode" in ahead.table() and "reverse-mode" in back.table()
    assert "NaN" not in back.table()
    flagged = gradient_check(lambda t: jnp.where(t > 2.2, jnp.nan, t**3), 2.0, [0.5], show=False)
    assert "check_frames" in flagged.table()
    with pytest.raises(ValueError, match="mode"):
        gradient_check(lambda t: t**3, 2.0, [0.1], show=False, mode="secant")


def test_secant_half_steps_are_the_gradient_checks_steps_in_scene_units():
    """±1° of φ; ±10 % of c, at least ±20 Pa but at most 80 % of c; ±10 % of κ."""
    phi, c, k = (fp.PARAMETERS[n] for n in ("friction_angle", "cohesion", "permeability"))
    assert float(phi.secant_half_step(30.0)) == pytest.approx(1.0)
    assert [float(c.secant_half_step(v)) for v in (10.0, 25.0, 300.0)] == pytest.approx(
        [8.0, 20.0, 30.0]
    )
    assert float(k.secant_half_step(2e-9)) == pytest.approx(2e-10)


def test_secant_gradient_is_the_derivative_of_the_step_averaged_loss():
    """For residuals linear in the value the secant Jacobian is exact; for r = sin(k c) it is
    the derivative averaged over ±h, sin(kh)/(kh) times the exact one, so it ignores wiggles
    shorter than the step. Both carried to u = log(c/100) by dc/du = c."""
    from fitting.calibrate import loss_and_gradient

    params = fp.lookup("cohesion")
    k = 0.3  # [1/Pa]: a wiggle of 21 Pa

    def wiggly(v):
        return jnp.stack([(v[0] - 90.0) / 100.0, 0.01 * jnp.sin(k * v[0])])

    c0 = 10.0 * np.pi / k  # a crest of the wiggle's slope: cos(k c0) = 1
    u0 = jnp.asarray([np.log(c0 / 100.0)], jnp.float32)
    h = float(params[0].secant_half_step(c0))
    _, _, jac_f, _ = loss_and_gradient(wiggly, params, "forward")(u0)
    _, _, jac_s, _ = loss_and_gradient(wiggly, params, "secant")(u0)
    assert float(jac_s[0, 0]) == pytest.approx(c0 / 100.0, rel=1e-3)  # the linear part: exact
    kh = k * h
    assert float(jac_s[1, 0]) == pytest.approx(float(jac_f[1, 0]) * np.sin(kh) / kh, rel=1e-2)
    assert abs(float(jac_f[1, 0])) > 5 * abs(float(jac_s[1, 0]))


def test_secant_gradient_is_the_central_secant_of_the_loss_itself():
    """With residuals that curve on the step's scale, r = ((φ − 27)², 0.1 (φ − 30)³)/10, the
    secant gradient equals (L(φ + 1°) − L(φ − 1°))/2° · dφ/du of L = mean r² computed by hand,
    and differs from 2 Jᵀ r(φ)/N by the residuals' curvature."""
    from fitting.calibrate import loss_and_gradient

    params = fp.lookup("friction_angle")

    def residuals_of(phi):
        return np.array([(phi - 27.0) ** 2, 0.1 * (phi - 30.0) ** 3]) / 10.0

    def curved(v):
        return jnp.stack([(v[0] - 27.0) ** 2, 0.1 * (v[0] - 30.0) ** 3]) / 10.0

    def loss_of(phi):
        return float(np.mean(residuals_of(phi) ** 2))

    phi0 = 28.0
    u0 = jnp.asarray([params[0].transform.inverse(phi0)], jnp.float32)
    dphi_du = float(jax.grad(params[0].transform.forward)(u0[0]))
    _, grad, jac, r = loss_and_gradient(curved, params, "secant")(u0)
    by_hand = (loss_of(phi0 + 1.0) - loss_of(phi0 - 1.0)) / 2.0 * dphi_du
    assert float(grad[0]) == pytest.approx(by_hand, rel=2e-3)
    gauss_newton_form = float(2.0 * jac[:, 0] @ r / r.size)
    assert abs(gauss_newton_form - by_hand) > 0.02 * abs(by_hand)


def wet_column(kappa: float) -> dict:
    """A porous sand column 5 × 4 against the left wall beside a pool 8 × 2, 0.1 s."""
    return {
        "name": "wet_column",
        "domain": {"dim": 2, "lower": [0.0, 0.0], "upper": [0.2, 0.06], "spacing": 0.01},
        "time": {"duration": 0.1, "frame_every": 0.05},
        "water": {"speed_of_sound": 7.0},
        "sand": {
            "cohesion": 50.0,
            "porosity": 0.4,
            "permeability": kappa,
            "capillary_pressure": 4000.0,
        },  # fmt: skip
        "neighbors": {"backend": "jax"},
        "body": [
            {"material": "sand", "shape": "box", "lower": [0.0, 0.0], "upper": [0.05, 0.04]},
            {"material": "water", "shape": "box", "lower": [0.05, 0.0], "upper": [0.13, 0.02]},
        ],
        "output": {"formats": ["npz"], "preview": False},
    }


@pytest.fixture(scope="module")
def wet_run(tmp_path_factory):
    """The wet column's run at κ = 1e-9 m² in a folder, and the scene at that κ."""
    from jaxsand import driver, load_scene

    out = tmp_path_factory.mktemp("wet") / "run"
    scene = load_scene(wet_column(1e-9))
    driver.simulate(scene, out, progress=False)
    return out, scene


@pytest.mark.xdist_group("fitting_wet_run")  # the fixture runs once
def test_a_porous_run_is_a_target_with_its_absorbed_water(wet_run):
    """A porous run's target holds the absorbed water's profile, whose area is the water the
    sand holds (Σ m_f / ρ_w, over floor points that reach past the walls); the fit's residuals
    vanish at the run's κ (the run's own backend) and grow with κ off by 3× either way, more
    the further."""
    from fitting.problem import densities_of, make_problem, profile_grid, residuals
    from fitting.targets import from_run
    from jaxsand.io import load_frames

    out, scene = wet_run
    bins, width = profile_grid(scene)
    target = from_run(out, bins, width, densities_of(scene))
    assert target.materials == ("water", "sand", "absorbed")
    last = load_frames(out)[-1]
    held = float(np.sum(np.where(last["kind"] == 2, last["absorbed"], 0.0))) / 1000.0
    wide = np.linspace(-0.05, 0.25, 121)
    area = float(np.trapezoid(from_run(out, wide, width, densities_of(scene)).profiles[2, -1],
                              wide))  # fmt: skip
    assert held > 0 and area == pytest.approx(held, rel=0.02)
    problem = make_problem(scene, fp.lookup("permeability"), target)
    rms = jax.jit(lambda v: jnp.sqrt(jnp.mean(residuals(problem, v) ** 2)))
    size = [float(rms(jnp.asarray([k])))
            for k in (1e-9, 3e-9, 0.33e-9, 0.1e-9)]  # fmt: skip
    assert size[0] < 1e-4 and min(size[1:]) > 20 * size[0], size
    assert size[3] > size[1], size


@pytest.mark.xdist_group("fitting_wet_run")  # the fixture runs once
def test_permeability_and_absorbed_targets_need_porous_sand(wet_run):
    from fitting.problem import make_problem, profile_grid
    from jaxsand import load_scene

    dry = wet_column(1e-9)
    dry["sand"] = {"cohesion": 50.0}
    scene = load_scene(dry)
    bins, width = profile_grid(scene)
    held = Target(("sand", "absorbed"), np.array([0.05]), bins, np.zeros((2, 1, len(bins))),
                  width, "test")  # fmt: skip
    with pytest.raises(ValueError, match="acts only in porous sand"):
        make_problem(scene, fp.lookup("permeability"), held)
    with pytest.raises(ValueError, match="not porous"):
        make_problem(scene, fp.lookup("cohesion"), held)


def test_wetting_depth_and_absorbed_fraction_of_a_known_state():
    """Held water 1 kg at 0.3 m and 3 kg at 0.5 m beyond a face at 0.2 m: depth 0.25 m (0.15 m
    measured from a face at 0.6 m the other way); 2 kg of free water: fraction 4/6. A water
    particle's absorbed field and a free slot do not count."""
    from fitting.profiles import absorbed_fraction, wetting_depth

    x = jnp.asarray([[0.3, 0.0], [0.5, 0.0], [0.1, 0.0], [0.9, 0.0]])
    kind = jnp.asarray([2, 2, 1, 0])
    absorbed = jnp.asarray([1.0, 3.0, 5.0, 7.0])
    mass = jnp.asarray([10.0, 10.0, 2.0, 9.0])
    assert float(wetting_depth(x, kind, absorbed, 0.2)) == pytest.approx(0.25)
    assert float(wetting_depth(x, kind, absorbed, 0.6, direction=-1.0)) == pytest.approx(0.15)
    assert float(absorbed_fraction(kind, mass, absorbed)) == pytest.approx(4.0 / 6.0)
    assert float(wetting_depth(x, kind, jnp.zeros(4), 0.2)) == 0.0


@pytest.mark.xdist_group("fitting_wet_run")  # the fixture runs once
def test_a_problem_from_jittered_starts_stacks_their_residuals(wet_run):
    """With starts = 2 the residuals are those of the two jittered starts (the same at every
    call: common random numbers) one after the other, the second's those of a one-start problem
    from it, so the loss is the mean of the two starts' losses; starts = 0 is a clear error. With
    jitter = PACKING the starts are ``fitting.runs.packings``; a jitter of 0 or half a spacing
    is a clear error."""
    from fitting.problem import (
        densities_of,
        jittered_starts,
        make_problem,
        profile_grid,
        residuals,
    )
    from fitting.runs import PACKING, packings
    from fitting.targets import from_run

    out, scene = wet_run
    bins, width = profile_grid(scene)
    target = from_run(out, bins, width, densities_of(scene))
    params = fp.lookup("permeability")
    two = make_problem(scene, params, target, starts=2)
    v = jnp.asarray([3e-9])
    stacked = np.asarray(jax.jit(lambda a: residuals(two, a))(v))
    assert stacked.shape == (two.n_residuals,) == (2 * target.profiles.size,)
    states = jittered_starts(two)
    moved = np.abs(np.asarray(states.x[0]) - np.asarray(scene.state.x))
    assert 0 < moved.max() <= 1e-3 * scene.cfg.spacing * (1 + 1e-5)
    second = make_problem(scene._replace(state=jax.tree.map(lambda a: a[1], states)), params,
                          target)  # fmt: skip
    alone = np.asarray(jax.jit(functools.partial(residuals, second))(v))
    # the same run up to rounding (compiled inside the map or alone)
    np.testing.assert_allclose(stacked.reshape(2, -1)[1], alone, rtol=0, atol=5e-5)
    apart = np.max(np.abs(stacked.reshape(2, -1)[0] - stacked.reshape(2, -1)[1]))
    print(f"the two starts' residuals differ by up to {apart:.3g}")
    assert apart > 5e-5
    with pytest.raises(ValueError, match="at least 1"):
        make_problem(scene, params, target, starts=0)

    packed = make_problem(scene, params, target, starts=2, jitter=PACKING)
    for k, state in enumerate(packings(scene.state, scene.cfg.spacing, 2, seed=1)):
        moved = np.asarray(jittered_starts(packed).x[k]) - np.asarray(scene.state.x)
        alive = np.asarray(scene.state.alive)
        top = PACKING * scene.cfg.spacing
        assert 0.5 * top < np.abs(moved[alive]).max() <= top * (1 + 1e-5)
        np.testing.assert_array_equal(np.asarray(state.x), np.asarray(jittered_starts(packed).x[k]))
    for bad in (0.0, 0.5):
        with pytest.raises(ValueError, match="jitter"):
            make_problem(scene, params, target, starts=2, jitter=bad)
