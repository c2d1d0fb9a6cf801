"""The calibration layer's pieces: parameter transforms, targets from CSV and from runs, the fit's
problem, ``calibrate`` on a function with a known minimum, and ``sweep`` (vmapped batches equal
single runs; sharded over four host devices equal unsharded)."""

from __future__ import annotations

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
    gn = calibrate(residual_fn, params, init, optimizer=gauss_newton(), max_steps=30,
                   progress=False)  # fmt: skip
    assert abs(gn.values["friction_angle"] - 31.0) < 0.03 and gn.steps < 30, gn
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


def test_gauss_newton_std_of_a_linear_model():
    """For r = a·v − y with noise of variance σ² on n points, std(v) = σ / (|a| √n)."""
    rng = np.random.default_rng(0)
    n, a, sigma = 400, 2.0, 0.1
    y = jnp.asarray(a * 3.0 + sigma * rng.standard_normal(n), jnp.float32)
    v = 3.0
    std = gauss_newton_std(np.full((n, 1), a), a * v - np.asarray(y))
    assert std[0] == pytest.approx(sigma / (a * np.sqrt(n)), rel=0.1)


def test_parse_range_and_grid():
    name, values = parse_range("cohesion=0:500:3")
    assert name == "cohesion" and list(values) == [0.0, 250.0, 500.0]
    g = grid({"a": [1.0, 2.0], "b": [5.0, 6.0, 7.0]})
    assert list(g["a"]) == [1, 1, 1, 2, 2, 2] and list(g["b"]) == [5, 6, 7, 5, 6, 7]


def _model(v):
    """A small nonlinear function of a parameter set, like a run's measures."""
    return {"a": jnp.sin(v[0]) * v[1], "b": jnp.cumsum(v) ** 2}


def test_sweep_equals_single_calls_in_chunks():
    values = np.random.default_rng(1).uniform(0.0, 2.0, (7, 2))
    out = sweep(_model, values, chunk=3)
    single = [jax.jit(_model)(jnp.asarray(v, jnp.float32)) for v in values]
    np.testing.assert_allclose(out["a"], [s["a"] for s in single], rtol=1e-6)
    np.testing.assert_allclose(out["b"], np.stack([s["b"] for s in single]), rtol=1e-6)


SHARDED = textwrap.dedent(
    """
    import os, sys
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
    import jax, numpy as np
    sys.path.insert(0, {tests!r})
    from test_sand_plastic_gradients import small_collapse
    from fitting import parameters as fp
    from fitting.cli import observables
    from fitting.sweep import sweep
    assert len(jax.devices()) == 4
    scene = small_collapse(0.0)
    scene = scene._replace(n_frames=1, steps_per_frame=40)
    pars = fp.lookup("friction_angle,cohesion")
    values = np.array([[25.0, 0.0], [30.0, 50.0], [35.0, 100.0], [40.0, 0.0], [28.0, 20.0]])
    fn = lambda v: observables(scene, v, pars)
    sharded = sweep(fn, values)
    plain = sweep(fn, values, devices=jax.devices()[:1])
    for k in plain:
        np.testing.assert_allclose(sharded[k], plain[k], rtol=1e-5, atol=1e-7)
    assert np.ptp(plain["centroid_x"]) > 0
    print("ok", sorted(plain))
    """
)


def test_sweep_sharded_over_four_host_devices_equals_unsharded():
    """With XLA_FLAGS=--xla_force_host_platform_device_count=4 a sweep of five runs of a small
    collapse (padded to eight, two a device) equals the same sweep on one device."""
    tests = os.path.dirname(__file__)
    proc = subprocess.run([sys.executable, "-c", SHARDED.format(tests=tests)],
                          capture_output=True, text=True, timeout=600)  # fmt: skip
    assert proc.returncode == 0 and "ok" in proc.stdout, proc.stderr[-3000:]


def test_secant_gradient_is_the_derivative_of_the_step_averaged_loss():
    """For residuals linear in u the secant Jacobian is exact; for r = sin(k u) it is the
    derivative averaged over ±δ, sin(kδ)/(kδ) times the exact one, so it ignores wiggles
    shorter than the step."""
    params = fp.lookup("cohesion")  # u = log(c / 100)
    from fitting.calibrate import SECANT_STEP, loss_and_gradient

    def wiggly(v):
        u = jnp.log(v[0] / 100.0)
        return jnp.stack([u - 0.3, 0.01 * jnp.sin(200.0 * u)])

    u0 = jnp.asarray([0.1], jnp.float32)
    _, _, jac_f, _ = loss_and_gradient(wiggly, params, "forward")(u0)
    _, _, jac_s, _ = loss_and_gradient(wiggly, params, "secant")(u0)
    assert float(jac_s[0, 0]) == pytest.approx(1.0, rel=1e-3)  # the linear part: exact
    kd = 200.0 * SECANT_STEP
    assert float(jac_s[1, 0]) == pytest.approx(float(jac_f[1, 0]) * np.sin(kd) / kd, abs=2e-3)
    assert abs(float(jac_f[1, 0])) > 10 * abs(float(jac_s[1, 0]))
