"""Is the gradient informative? The reverse-mode derivative of a loss beside its secant slopes.

A derivative can match a 1e-8 finite difference and still be useless to an optimiser: through a
long collapse the loss is rough on small scales, and the derivative is the slope of the roughness.
What a descent needs is the slope over the steps it takes. ``gradient_check`` prints the
derivative of a loss with respect to one scalar parameter (reverse mode, or forward mode as
``calibrate``'s default ``gradient="forward"`` takes it: the same derivative, at about 2.7–3.5
forward runs through a long rollout against reverse mode's 3.6–4.2 through runs for reverse mode,
``fitting.runs.parameter_loss(..., reverse=True)``, and 4.3–4.9 through runs without,
docs/benchmarks.md) beside the secant slopes
(f(θ + δ) − f(θ − δ))/(2δ) over a few step sizes δ, so a user sees, for a scene, a loss and a
parameter, whether the gradient is informative before fitting.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class GradientCheck(NamedTuple):
    """``gradient_check``'s outcome: value f(θ), gradient df/dθ, steps δ [S], secants [S]
    (central), ratios gradient/secant [S], and mode, how the gradient was taken ("reverse" or
    "forward")."""

    value: float
    gradient: float
    steps: np.ndarray
    secants: np.ndarray
    ratios: np.ndarray
    mode: str = "reverse"

    def table(self, name: str = "θ") -> str:
        """The check as a text table."""
        lines = [
            f"f({name}) = {self.value:.6g}, {self.mode}-mode df/d{name} = {self.gradient:.6g}",
            f"{'step':>12} {'secant':>14} {'gradient/secant':>16}",
        ]
        for d, s, r in zip(self.steps, self.secants, self.ratios, strict=True):
            lines.append(f"{d:12.4g} {s:14.6g} {r:16.3f}")
        if not np.all(np.isfinite([self.value, self.gradient, *self.secants])):
            lines.append("NaN: a run of the loss raised a diagnostics flag (its frames are NaN); "
                         "fitting.runs.check_frames with that run's arguments says what to "
                         "change")  # fmt: skip
        return "\n".join(lines)


def gradient_check(
    loss: Callable,
    theta: float,
    steps: Sequence[float],
    name: str = "θ",
    show: bool = True,
    mode: str = "reverse",
) -> GradientCheck:
    """df/dθ of ``loss`` (a function of one scalar, e.g. a run's loss as a function of
    ``sand.cohesion``) at ``theta``, by ``mode`` "reverse" (``jax.value_and_grad``) or "forward"
    (``jax.jvp``), beside the central secants over ``steps`` (in θ's units); the secants' values
    run in one vmapped batch. Prints the table unless ``show`` is False."""
    if mode == "reverse":
        value, grad = jax.value_and_grad(loss)(theta)
    elif mode == "forward":
        at = jnp.asarray(theta)  # the default float dtype, as jax.grad would trace θ
        value, grad = jax.jvp(loss, (at,), (jnp.ones_like(at),))
    else:
        raise ValueError(f"mode must be 'reverse' or 'forward', got {mode!r}")
    d = np.asarray(steps, np.float64)
    points = np.concatenate([theta + d, theta - d]).astype(np.float32)
    values = np.asarray(jax.vmap(loss)(points), np.float64)
    secants = (values[: len(d)] - values[len(d) :]) / (2.0 * d)
    grad = float(grad)
    ratios = np.where(secants != 0.0, grad / np.where(secants != 0.0, secants, 1.0), np.inf)
    check = GradientCheck(float(value), grad, d, secants, ratios, mode)
    if show:
        print(check.table(name))
    return check
