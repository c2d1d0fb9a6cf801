"""Are the gradients of a collapse informative? Reverse mode beside secants, over whole collapses.

A 2D column (a = 0.5, L0 = 0.2 m, ``--across`` particles across) of elastoplastic sand collapses
for ``--duration`` seconds. The loss is the height-profile loss (``fitting.profiles``, profiles
smoothed over two spacings) at every ``--frame`` seconds against the profiles of a target run at
(φ*, c*) = (``--target``). At each point (φ, c) it prints, for φ and for c:

  plain    the reverse-mode derivative from the unjittered start,
  fit      the mean of the reverse-mode derivatives over four starts jittered by 1e-3 spacing
           (an average over starts; ``benchmarks/fit_recovery.py --secants`` checks the secant
           gradient of ``fitting.calibrate`` that cohesive fits descend),
  secant   the central secant over ±1° (φ) or ±10 % of c (±20 Pa where c < 200 Pa), averaged
           over the same four starts,

and the ratios to the secant. Usage:

    python benchmarks/sand_gradients.py --points 25:0,30:100,35:300 --across 20
"""

from __future__ import annotations

import argparse
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from fitting.profiles import height_profile, profile_loss
from fitting.runs import frames, jittered
from jaxsand import load_scene
from jaxsand.core.params import with_leaf
from jaxsand.core.state import SAND

L0, ASPECT = 0.2, 0.5


def column(across: int, duration: float, frame: float):
    dx = L0 / across
    h0 = ASPECT * L0
    return load_scene(
        {
            "domain": {"dim": 2, "lower": [0, 0], "upper": [3 * L0, 1.25 * h0], "spacing": dx},
            "time": {"duration": duration, "frame_every": frame},
            "sand": {"friction_angle": 30.0},
            "body": [{"material": "sand", "shape": "box", "lower": [0, 0], "upper": [L0, h0]}],
        }
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--points", default="25:0,30:100,35:300")
    ap.add_argument("--target", default="30:50")
    ap.add_argument("--across", type=int, default=20)
    ap.add_argument("--duration", type=float, default=1.0)
    ap.add_argument("--frame", type=float, default=0.2)
    ap.add_argument("--starts", type=int, default=4)
    args = ap.parse_args()
    scene = column(args.across, args.duration, args.frame)
    dx, spf, n_frames = scene.cfg.spacing, scene.steps_per_frame, scene.n_frames
    n_steps = spf * n_frames
    bins = jnp.arange(0.0, 3 * L0, dx) + 0.5 * dx
    rho = scene.params.sand.density
    print(
        f"{int(np.sum(np.asarray(scene.state.kind) == SAND))} particles, {n_steps} steps of "
        f"{scene.cfg.dt:.3g} s, frames every {args.frame} s"
    )

    def params_at(phi_deg, c):
        p = with_leaf(scene.params, "sand.friction_angle", math.radians(phi_deg))
        return with_leaf(p, "sand.cohesion", c)

    def profiles(params, state):
        fr = frames(scene, params, n_steps, spf, state)
        return jax.vmap(lambda x, k, m: height_profile(x, k, m, SAND, rho, bins, 2 * dx))(
            fr.x, fr.kind, fr.mass
        )

    phi_t, c_t = (float(v) for v in args.target.split(":"))
    target = jax.jit(profiles)(params_at(phi_t, c_t), scene.state)

    def loss(theta, state):
        p = with_leaf(with_leaf(scene.params, "sand.friction_angle", theta[0]),
                      "sand.cohesion", theta[1])  # fmt: skip
        return profile_loss(profiles(p, state), target, ASPECT * L0)

    value_grad = jax.jit(jax.value_and_grad(loss))
    value = jax.jit(loss)
    keys = jax.random.split(jax.random.PRNGKey(0), args.starts)
    starts = [jittered(scene.state, dx, 1e-3, k) for k in keys]
    for point in args.points.split(","):
        phi, c = (float(v) for v in point.split(":"))
        theta = jnp.asarray([math.radians(phi), c], jnp.float32)
        t0 = time.perf_counter()
        f0, g_plain = value_grad(theta, scene.state)
        grads = np.stack([np.asarray(value_grad(theta, s)[1]) for s in starts])
        steps = [math.radians(1.0), max(0.1 * c, 20.0)]
        secants = []
        for k, d in enumerate(steps):
            e = jnp.zeros(2).at[k].set(d)
            sec = [(float(value(theta + e, s)) - float(value(theta - e, s))) / (2 * d)
                   for s in starts]  # fmt: skip
            secants.append(np.mean(sec))
        fit = grads.mean(axis=0)
        for k, (name, unit) in enumerate((("phi", "1/deg"), ("c", "1/Pa"))):
            scale = math.radians(1.0) if k == 0 else 1.0
            print(
                f"phi={phi:4.1f} c={c:6.1f} loss={float(f0):.4g} d/d{name} [{unit}]: "
                f"plain {float(g_plain[k]) * scale:+.4g}  fit {fit[k] * scale:+.4g}  "
                f"secant {secants[k] * scale:+.4g}  fit/secant {fit[k] / secants[k]:.2f}  "
                f"plain/secant {float(g_plain[k]) / secants[k]:.2f}",
                flush=True,
            )
        print(f"  ({time.perf_counter() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
