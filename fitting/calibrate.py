"""``calibrate``: gradient descent of a residual loss with optax, and the uncertainty of its result.

The optimiser moves the parameters' unconstrained coordinates u (``fitting.parameters``: log
for cohesion, a logit for the friction angle). The default is Adam on a cosine-decaying step,
after clipping the gradient's norm, wrapped in ``optax.apply_if_finite`` so that a step whose
loss or gradient is not finite is skipped (and counted). The descent stops early when the best
loss has not fallen by ``rtol`` of itself over ``patience`` steps, or when a step moves no
coordinate u by more than ``xtol`` (1e-3: 0.1 % of a cohesion, 0.014° of a friction angle near
30°), and returns the best values it visited.

Gradients: with few parameters (a fit learns two or three) forward mode is cheaper than reverse
mode through a long rollout and yields the Jacobian J of the residuals, so ``gradient="forward"``
(the default) computes J by ``jax.jacfwd`` and ∇L = 2 Jᵀr / N; ``"reverse"`` uses
``jax.value_and_grad``. Both differentiate the same JAX code as the value.

Where the loss is rough on small scales (a cohesive collapse: the tension cut tears particles off
at thresholds, and the loss of a whole run to rest wiggles at the scale of tenths of a degree),
the exact derivative is the slope of the wiggles, not the trend. ``gradient="secant"`` is the
smoothed estimate, from 2P + 1 runs made in one batch: the gradient is the central secant of the
loss itself over ± each parameter's half-step hᵢ in scene units
(``Parameter.secant_half_step``: ±1° of φ, ±10 % of c and at least ±20 Pa, ±10 % of κ, the
steps over which the sand model's gradients are checked), (L(v + hᵢeᵢ) − L(v − hᵢeᵢ))/(2hᵢ) =
2 Jᵢᵀ r̄ᵢ / N with Jᵢ the residuals' central secant and r̄ᵢ their mean over the two points, carried
to u by dv/du; it is the derivative of the loss averaged over that step, which is what a descent
over such steps needs. It is not 2 Jᵀ r(v) / N: where the residuals curve on the step's scale (a
cohesive collapse along φ), r(v) differs from r̄ᵢ and that product has another slope
(docs/fitting.md).

The standard deviations are the Gauss–Newton (Laplace) estimate at the result: with J the
Jacobian of the residuals with respect to the parameters (scene units) and σ² = Σ r² / (n − P)
over n independent residuals, Cov = σ² (JᵀJ)⁻¹: the per-point variance Σ r²/N_total, with the
information JᵀJ/σ²_point of N_total points discounted to that of n. The profiles' points are
correlated by their smoothing, so n is the number of independent values
(``Problem.n_independent``), not the number of points.

That σ² counts the misfit only. A target made by the model itself from the same start is met
almost exactly at the optimum, and the std would be near zero; yet the fitted values move by
tenths of a degree when the collapse starts from particles moved by a thousandth of a spacing
(the loss is rough on that scale, docs/fitting.md). With ``replicates`` (values -> residuals
[K, N] of K runs at the result from jittered starts, ``fitting.problem.start_replicates``), each
run's residuals give the minimum of the linear model, shifted by δθ_k = (JᵀJ)⁻¹ Jᵀ (r_k − r̄);
their covariance over the K runs (unbiased) is the scatter a jittered start puts into the fit,
and Cov = σ² (JᵀJ)⁻¹ + Cov_K(δθ). Against measured profiles, whose misfit already holds one
start's share of that scatter, the sum counts it twice: it errs on the wide side.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from .parameters import Parameter
from .sweep import over_devices


class Calibration(NamedTuple):
    """The outcome of ``calibrate``: ``values`` and ``std`` {name: scene units}, the
    ``residuals`` [N] at the values, ``std_starts`` {name: scene units}: the part of the std
    from the scatter of the replicate runs (None without ``replicates``), the ``loss`` at each
    step, the ``path`` of values at each step [{name: value}], the ``steps`` taken, whether it
    ``converged`` (stopped early), the ``skipped`` non-finite steps, the wall time."""

    values: dict[str, float]
    std: dict[str, float]
    residuals: np.ndarray
    std_starts: dict[str, float] | None
    loss: list[float]
    path: list[dict[str, float]]
    steps: int
    converged: bool
    skipped: int
    wall_s: float


def default_optimizer(learning_rate: float, max_steps: int, clip: float):
    """Adam on a cosine decay from ``learning_rate`` to a tenth of it over ``max_steps``, after
    clipping the gradient's global norm to ``clip``, skipping non-finite steps."""
    schedule = optax.cosine_decay_schedule(learning_rate, max(1, max_steps), alpha=0.1)
    return optax.apply_if_finite(
        optax.chain(optax.clip_by_global_norm(clip), optax.adam(schedule)),
        max_consecutive_errors=5,
    )


class GaussNewtonState(NamedTuple):
    """``gauss_newton`` keeps no state."""


def gauss_newton(damping: float = 1e-3, max_step: float = 0.3):
    """A damped Gauss–Newton step as an optax transformation: Δu = −(JᵀJ + λ D)⁻¹ Jᵀ r, with
    J [N, P] and r [N] the residuals' Jacobian and values (the extra arguments ``jacobian`` and
    ``residuals`` that ``calibrate`` passes), D the diagonal of JᵀJ, λ = ``damping``
    (Levenberg–Marquardt's scaling), and the step cut to ``max_step`` per coordinate (a trust
    region: 0.3 in u is 30 % of a cohesion). Near the optimum of a residual loss it converges in
    a few steps where Adam needs tens; it needs the Jacobian (forward-mode or secant gradients).
    It steps by the residuals' linear model, not by the gradient it is given: on secant
    gradients the model's slope 2 Jᵀr/N differs from the loss's secant where the residuals curve
    (module docstring), and descending the loss's secant with JᵀJ as the curvature instead left
    the joint fit of φ and c to a finer target at its start (docs/fitting.md)."""

    def init(params):
        del params
        return GaussNewtonState()

    def update(updates, state, params=None, *, jacobian=None, residuals=None, **extra):
        del params, extra
        if jacobian is None or residuals is None:
            raise ValueError(
                'gauss_newton needs the Jacobian: calibrate(..., gradient="forward" or "secant")'
            )
        jtj = jacobian.T @ jacobian
        lhs = jtj + damping * jnp.diag(jnp.diag(jtj)) + 1e-12 * jnp.eye(jtj.shape[0])
        step = -jnp.linalg.solve(lhs, jacobian.T @ residuals)
        scale = jnp.minimum(1.0, max_step / jnp.maximum(jnp.max(jnp.abs(step)), 1e-30))
        return (step * scale).astype(updates.dtype), state

    return optax.GradientTransformationExtraArgs(init, update)


OPTIMIZERS = ("adam", "gauss-newton")
GRADIENTS = ("forward", "secant", "reverse")


def make_optimizer(name: str, learning_rate: float, max_steps: int, clip: float):
    """The optimizer called ``name`` in OPTIMIZERS (``default_optimizer`` for "adam"), skipping
    non-finite steps."""
    if name == "adam":
        return default_optimizer(learning_rate, max_steps, clip)
    if name == "gauss-newton":
        return optax.apply_if_finite(gauss_newton(), max_consecutive_errors=5)
    raise ValueError(f"optimizer must be one of {list(OPTIMIZERS)}, got {name!r}")


def _to_values(parameters, u):
    return jnp.stack([p.transform.forward(u[i]) for i, p in enumerate(parameters)])


def loss_and_gradient(residual_fn: Callable, parameters, gradient: str = "forward"):
    """u [P] -> (L(u), ∇_u L [P], J [N, P] or None, r [N] or None) with L the mean square of
    ``residual_fn`` (of values [P] in scene units), jitted; ``gradient`` "forward" (jacfwd, with
    the Jacobian and residuals), "secant" (the loss's central secants over ± each parameter's
    ``secant_half_step``, and J the residuals', from one batch of 2P + 1 runs split over the jax
    devices, ``fitting.sweep.over_devices``: vmapped on an accelerator, one after another on a
    CPU) or "reverse" (value_and_grad, without J and r)."""

    def resid_u(u):
        return residual_fn(_to_values(parameters, u))

    if gradient == "forward":

        def fn(u):
            jac, r = jax.jacfwd(lambda a: (resid_u(a), resid_u(a)), has_aux=True)(u)
            return jnp.mean(r * r), 2.0 * (jac.T @ r) / r.size, jac, r

    elif gradient == "secant":

        def fn(u):
            v = _to_values(parameters, u)
            h = jnp.stack([p.secant_half_step(v[i]) for i, p in enumerate(parameters)])
            dv_du = jnp.stack(
                [jax.grad(p.transform.forward)(u[i]) for i, p in enumerate(parameters)]
            )
            points = jnp.concatenate([v[None, :], v + jnp.diag(h), v - jnp.diag(h)])
            rs = over_devices(residual_fn)(points)
            r, p = rs[0], u.shape[0]
            jac_v = ((rs[1 : 1 + p] - rs[1 + p :]) / (2.0 * h[:, None])).T
            losses = jnp.mean(rs * rs, axis=1)
            grad_v = (losses[1 : 1 + p] - losses[1 + p :]) / (2.0 * h)
            return losses[0], grad_v * dv_du, jac_v * dv_du[None, :], r

    elif gradient == "reverse":

        def fn(u):
            value, grad = jax.value_and_grad(lambda a: jnp.mean(resid_u(a) ** 2))(u)
            return value, grad, None, None

    else:
        raise ValueError(f"gradient must be one of {list(GRADIENTS)}, got {gradient!r}")
    return jax.jit(fn)


def start_scatter(jacobian, replicates) -> np.ndarray:
    """Cov_K(δθ) [P, P]: the covariance over K ≥ 2 replicate runs (residuals [K, N]) of the
    minimum of the residuals' linear model (Jacobian [N, P]), δθ_k = (JᵀJ)⁻¹ Jᵀ (r_k − r̄)
    (module docstring)."""
    jac, reps = np.asarray(jacobian, np.float64), np.asarray(replicates, np.float64)
    if reps.ndim != 2 or reps.shape[0] < 2 or reps.shape[1] != jac.shape[0]:
        raise ValueError(
            f"replicates must be residuals [K >= 2, {jac.shape[0]}], got {list(reps.shape)}"
        )
    shifts = (np.linalg.pinv(jac.T @ jac) @ jac.T @ (reps - reps.mean(axis=0)).T).T
    return np.atleast_2d(np.cov(shifts, rowvar=False, ddof=1))


def gauss_newton_std(
    jacobian, residuals, n_independent: float | None = None, replicates=None
) -> np.ndarray:
    """The Gauss–Newton standard deviations [P] of the parameters from the residuals' Jacobian
    [N, P] (with respect to the parameters in scene units) and values [N] at the result (module
    docstring), with n_independent independent residuals (default: all N), plus the scatter of
    the ``replicates`` [K, N] (``start_scatter``) where given."""
    jac, r = np.asarray(jacobian, np.float64), np.asarray(residuals, np.float64)
    n_total, p = jac.shape
    n = n_total if n_independent is None else n_independent
    sigma2 = float(r @ r) / max(n - p, 1.0)
    cov = sigma2 * np.linalg.pinv(jac.T @ jac)
    if replicates is not None:
        cov = cov + start_scatter(jac, replicates)
    return np.sqrt(np.maximum(np.diag(cov), 0.0))


def calibrate(
    residual_fn: Callable,
    parameters: Sequence[Parameter],
    init: dict[str, float],
    *,
    optimizer: optax.GradientTransformation | None = None,
    max_steps: int = 40,
    learning_rate: float = 0.1,
    clip: float = 1.0,
    rtol: float = 1e-3,
    patience: int = 6,
    xtol: float = 1e-3,
    gradient: str = "forward",
    n_independent: float | None = None,
    replicates: Callable | None = None,
    progress: bool = True,
    callback: Callable | None = None,
    diagnose: Callable | None = None,
) -> Calibration:
    """Fit ``parameters`` so that ``residual_fn(values [P]) -> r [N]`` is small in mean square.

    ``init`` {name: value} in scene units (each checked by its transform); ``optimizer`` an
    optax transformation of the unconstrained coordinates (default ``default_optimizer``); at
    most ``max_steps`` steps, stopping early (module docstring). ``replicates(values [P]) -> [K,
    N]``, run once at the result, adds the scatter of jittered starts to the std (module
    docstring). ``callback(step, values, loss)`` is called after each step; ``diagnose(values)``
    at a step whose loss or gradient is not finite, before it is skipped: it may raise, as
    ``fitting.problem.check_run`` does when the run there raised a diagnostics flag. Returns a
    Calibration."""
    t0 = time.perf_counter()
    parameters = tuple(parameters)
    for p in parameters:
        p.transform.check(p.name, init[p.name])
    u = jnp.stack([jnp.float32(p.transform.inverse(init[p.name])) for p in parameters])
    opt = optax.with_extra_args_support(
        optimizer or default_optimizer(learning_rate, max_steps, clip)
    )
    state = opt.init(u)
    value_grad = loss_and_gradient(residual_fn, parameters, gradient)

    @jax.jit
    def descend(u, state, grad, jac, r):
        updates, state = opt.update(grad, state, u, jacobian=jac, residuals=r)
        finite = jnp.all(jnp.isfinite(grad))
        return optax.apply_updates(u, updates), state, _to_values(parameters, u), finite

    names = [p.name for p in parameters]
    losses, path = [], []
    best, best_u, best_at, since, skipped, converged = math.inf, u, None, 0, 0, False
    bar = tqdm(total=max_steps, desc="fit", disable=not progress, unit="step")
    for step in range(max_steps):
        loss, grad, jac, r = value_grad(u)
        u_next, state_next, values, finite = descend(u, state, grad, jac, r)
        loss = float(loss)
        losses.append(loss)
        path.append(dict(zip(names, np.asarray(values, np.float64).tolist(), strict=True)))
        finite = math.isfinite(loss) and bool(finite)
        if not finite and diagnose is not None:
            diagnose(path[-1])
        skipped += not finite
        if finite and loss < best * (1.0 - rtol):
            best, best_u, best_at, since = loss, u, (jac, r), 0
        else:
            since += 1
        bar.update(1)
        bar.set_postfix(loss=f"{loss:.3g}", **{n: f"{v:.4g}" for n, v in path[-1].items()})
        if callback is not None:
            callback(step, path[-1], loss)
        moved = float(jnp.max(jnp.abs(u_next - u)))
        if since >= patience or (finite and moved < xtol):
            converged = True
            break
        u, state = u_next, state_next
    bar.close()
    values = np.asarray(_to_values(parameters, best_u), np.float64)
    if best_at is None or best_at[0] is None:  # reverse mode, or no finite step
        _, _, *best_at = loss_and_gradient(residual_fn, parameters, "forward")(best_u)
    jac_u, r = best_at
    dv_du = np.array([float(jax.grad(p.transform.forward)(best_u[i]))
                      for i, p in enumerate(parameters)])  # fmt: skip
    # the covariance in u (well scaled: a permeability's dv/du is ~1e-9), carried to the values
    # by the linearisation v(u) (the delta method): std_v = |dv/du| std_u
    reps, std_starts = None, None
    if replicates is not None:
        reps = np.asarray(jax.jit(replicates)(jnp.asarray(values, jnp.float32)))
        scatter = np.sqrt(np.maximum(np.diag(start_scatter(jac_u, reps)), 0.0)) * np.abs(dv_du)
        std_starts = dict(zip(names, scatter.tolist(), strict=True))
    std = gauss_newton_std(jac_u, r, n_independent, reps) * np.abs(dv_du)
    return Calibration(
        values=dict(zip(names, values.tolist(), strict=True)),
        std=dict(zip(names, std.tolist(), strict=True)),
        residuals=np.asarray(r),
        std_starts=std_starts,
        loss=losses,
        path=path,
        steps=len(losses),
        converged=converged,
        skipped=skipped,
        wall_s=time.perf_counter() - t0,
    )
