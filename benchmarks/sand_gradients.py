"""Is the gradient the fit descends informative? The fit's gradient, the exact derivative and the
jittered-start secants of the fit's loss over whole collapses, at points over φ and c.

The scene is the fit's 2D column of elastoplastic sand (examples/sand_column_fit_2d.toml): L0 =
0.2 m wide, ``--aspect`` times as high (0.5), at ``--spacing`` (0.005 m: 800 particles), with the
elastic wave speed five times the fastest flow √(2 g H0), run for ``--duration`` seconds (0.6: a
collapse to rest) with a frame every 0.1 s. The loss is the fit's (``fitting.problem.loss``: the
height profiles smoothed over two spacings, at every frame) against the run at ``--target``.
A column stands where its cut height 4c/(ρg) tan(45° + φ/2) exceeds its height (at a = 0.5,
above about 230 Pa at 30°); the default points collapse.
At each point (φ, c), for φ and, where c > 0, for c (fitted on a log scale, so not at c = 0):

  fit        the gradient ``fitting.calibrate`` returns (``gradient="secant"``: the loss's own
             central secant over ± each parameter's ``secant_half_step``, the reference's
             steps), carried to the scene's units, from the scene's start or, with
             ``--fit-starts K``, of the loss averaged over K jittered starts
             (``make_problem(..., starts=K)``; other starts than the reference's);
  plain      the exact derivative (``jax.jacfwd``; reverse mode computes the same number) of the
             loss of the frames up to each horizon t, the last horizon being the whole run;
  reference  the central secant of the same loss over ±1° (φ) or ±10 % of c (±20 Pa below
             200 Pa: ``Parameter.secant_half_step``), averaged over four starts jittered by
             1e-3 spacing
             (``fitting.runs.jittered``).

With ``--packings K`` all three are of the loss of K disordered packings (``fitting.runs.packings``,
``make_problem(..., starts=K, jitter=PACKING)``), and each of the reference's starts is those K
packings moved by 1e-3 spacing.

It prints a row per point and parameter with the reference's standard error (the starts' standard
deviation over √starts, as a share of their mean), the ratios to the reference, and the horizon: the
last frame time up to which the plain derivative of the loss up to that time stays within 25 %
of that loss's reference secant. The runs of each secant run as one batch over the jax devices
(``fitting.sweep.over_devices``; set XLA_FLAGS=--xla_force_host_platform_device_count=2 to use
two cores). Usage:

    python benchmarks/sand_gradients.py --points 25:0,30:100 --spacing 0.01    # a quick look
    python benchmarks/sand_gradients.py                                        # the 10 points
    python benchmarks/sand_gradients.py --points 35:0 --packings 4             # four packings
    python benchmarks/sand_gradients.py --points 34:150 --packings 4 --wall-friction load
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from fitting import parameters as fp
from fitting.calibrate import loss_and_gradient
from fitting.problem import checked, densities_of, make_problem, profile_grid, residuals
from fitting.runs import PACKING, jittered
from fitting.sweep import over_devices
from fitting.targets import from_run
from jaxsand import driver, load_scene
from jaxsand.core.state import SAND

L0, G = 0.2, 9.81
POINTS = "25:0,30:0,35:0,40:0,25:200,28:50,30:120,34:150,36:25,40:60"
WITHIN = 0.25


def column(spacing: float, aspect: float, duration: float, phi: float, c: float,
           wall_friction: str = "contact") -> dict:  # fmt: skip
    """The column of aspect ``aspect`` at ``spacing``, (φ [°], c [Pa]), the floor's friction
    ``wall_friction`` ([sand] wall_friction), as a scene dict."""
    h0 = aspect * L0
    return {
        "name": "sand_column_fit_2d",
        "domain": {"dim": 2, "lower": [0, 0], "upper": [2.5 * L0, 1.25 * h0], "spacing": spacing},
        "time": {"duration": duration, "frame_every": 0.1},
        "water": {"speed_of_sound": 5.0 * math.sqrt(2.0 * G * h0)},
        "sand": {
            "density": 1600.0,
            "friction_angle": phi,
            "cohesion": c,
            "wall_friction": wall_friction,
        },
        "body": [{"material": "sand", "shape": "box", "lower": [0, 0], "upper": [L0, h0]}],
        "output": {"formats": ["npz"], "preview": False},
    }


def point(problem, fit_problem, starts, at: np.ndarray):
    """The rows of one point: ``problem`` (one start) and ``fit_problem`` (the fit's starts) at
    values ``at`` [P]; ``starts`` the reference's stacked jittered States [S, ...]."""
    params, names = problem.parameters, [p.name for p in problem.parameters]
    m, f, b = problem.target.profiles.shape
    m = m * problem.starts  # the residuals of the problem's starts, stacked
    values = jnp.asarray(at, jnp.float32)
    # the fit's gradient (from the fit's starts)
    u = jnp.stack([p.transform.inverse(v) for p, v in zip(params, values, strict=True)])
    _, grad_u, _, _ = loss_and_gradient(lambda v: residuals(fit_problem, v), params, "secant")(u)
    dv_du = np.array([float(jax.grad(p.transform.forward)(u[i])) for i, p in enumerate(params)])
    fit = np.asarray(grad_u, np.float64) / dv_du
    # the exact derivative of the loss up to each horizon
    jac, r0 = jax.jit(jax.jacfwd(lambda v: (residuals(problem, v),) * 2, has_aux=True))(values)
    jac, r0 = np.asarray(jac, np.float64), np.asarray(r0, np.float64).reshape(m, f, b)
    jac = jac.reshape(m, f, b, len(names))
    counts = m * b * np.arange(1, f + 1)
    plain = 2.0 * np.cumsum(np.einsum("mfb,mfbp->fp", r0, jac), axis=0) / counts[:, None]
    # the reference: ± a step of each parameter from each jittered start, in one batch
    n_starts = jax.tree.leaves(starts)[0].shape[0]
    steps = np.array([float(p.secant_half_step(v)) for p, v in zip(params, at, strict=True)])
    rows = []
    for s in range(n_starts):
        for i in range(len(names)):
            for sign in (1.0, -1.0):
                rows.append([*(at + sign * steps[i] * np.eye(len(names))[i]), s])

    def run(row):
        state = jax.tree.map(lambda a: a[row[-1].astype(jnp.int32)], starts)
        scene = problem.scene._replace(state=state)
        return residuals(problem._replace(scene=scene), row[:-1])

    rs = np.asarray(jax.jit(over_devices(run))(jnp.asarray(rows, jnp.float32)), np.float64)
    sq = (rs.reshape(len(rows), m, f, b) ** 2).sum(axis=(1, 3))  # [rows, F]
    losses = np.cumsum(sq, axis=1) / counts  # [rows, F]: the loss up to each horizon
    losses = losses.reshape(n_starts, len(names), 2, f)
    secants = (losses[:, :, 0] - losses[:, :, 1]) / (2.0 * steps[None, :, None])  # [S, P, F]
    reference = secants.mean(axis=0)  # [P, F]
    out = []
    for i, name in enumerate(names):
        ratio_t = plain[:, i] / reference[i]
        ok = np.abs(ratio_t - 1.0) <= WITHIN
        horizon = 0.1 * (np.argmin(ok) if not ok.all() else f)
        sem = secants[:, i, -1].std(ddof=1) / math.sqrt(n_starts) if n_starts > 1 else math.nan
        out.append(
            (name, fit[i], plain[-1, i], reference[i, -1], secants[:, i, -1].min(),
             secants[:, i, -1].max(), sem / abs(reference[i, -1]), fit[i] / reference[i, -1],
             ratio_t[-1], horizon, ratio_t)
        )  # fmt: skip
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--points", default=POINTS, help="φ:c pairs [°:Pa], comma-separated")
    ap.add_argument("--target", default="32:80")
    ap.add_argument("--spacing", type=float, default=0.005)
    ap.add_argument("--aspect", type=float, default=0.5)
    ap.add_argument("--duration", type=float, default=0.6)
    ap.add_argument("--starts", type=int, default=4, help="the reference's jittered starts")
    ap.add_argument("--fit-starts", type=int, default=1, help="the fit's loss's starts")
    ap.add_argument("--packings", type=int, default=0,
                    help="the loss of K disordered packings (fitting.runs.packings) for all three "
                    "figures, each reference start the packings moved by 1e-3 spacing")  # fmt: skip
    ap.add_argument("--wall-friction", default="contact", choices=("contact", "load"),
                    help="[sand] wall_friction of the column and its target")  # fmt: skip
    args = ap.parse_args()
    if args.starts < 1 or args.fit_starts < 1:
        ap.error("--starts and --fit-starts count runs: at least 1")
    if args.packings and args.fit_starts > 1:
        ap.error("--packings sets the loss's starts; leave --fit-starts out")
    folder = Path(tempfile.mkdtemp())
    phi_t, c_t = (float(v) for v in args.target.split(":"))
    truth = load_scene(
        column(args.spacing, args.aspect, args.duration, phi_t, c_t, args.wall_friction)
    )
    driver.simulate(truth, folder / "target", progress=False)
    n_sand = int(np.sum(np.asarray(truth.state.kind) == SAND))
    print(f"{n_sand} particles, {truth.n_frames * truth.steps_per_frame} steps of "
          f"{truth.cfg.dt:.3g} s, target (φ, c) = ({phi_t:g}°, {c_t:g} Pa), the fit's secant "
          f"from {args.fit_starts} start(s), {args.packings or 'no'} packings, wall friction "
          f"{args.wall_friction!r}, "
          f"{jax.device_count()} device(s)")  # fmt: skip
    print("| φ [°] | c [Pa] | parameter | fit | plain | reference | the starts' secants "
          "| reference's standard error | fit / reference | plain / reference | horizon [s] "
          "| plain / reference at 0.1, 0.2, … s |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for pt in args.points.split(","):
        t0 = time.perf_counter()
        phi, c = (float(v) for v in pt.split(":"))
        scene = load_scene(
            column(args.spacing, args.aspect, args.duration, phi, c, args.wall_friction)
        )
        bins, width = profile_grid(scene)
        names = ("friction_angle", "cohesion") if c > 0 else ("friction_angle",)
        at = np.array([phi, c][: len(names)])
        target = from_run(folder / "target", bins, width, densities_of(scene))
        problem = checked(make_problem(scene, fp.lookup(names), target), at)
        if args.packings:
            problem = problem._replace(starts=args.packings, jitter=PACKING)
        keys = jax.random.split(jax.random.PRNGKey(0), args.starts)
        states = [jittered(problem.scene.state, args.spacing, 1e-3, k) for k in keys]
        starts = jax.tree.map(lambda *a: jnp.stack(a), *states)
        fit_problem = problem if args.packings else problem._replace(starts=args.fit_starts)
        rows = point(problem, fit_problem, starts, at)
        for name, fit, plain, ref, lo, hi, se, fr, pr, hz, ratio_t in rows:
            unit = "/°" if name == "friction_angle" else "/Pa"
            print(f"| {phi:g} | {c:g} | {name} | {fit:.3g}{unit} | {plain:.3g}{unit} | "
                  f"{ref:.3g}{unit} | {lo:.3g} to {hi:.3g} | {100 * se:.0f} % | **{fr:.2f}** | "
                  f"{pr:.2f} | {hz:.1f} | "
                  + ", ".join(f"{x:.2f}" for x in ratio_t) + " |", flush=True)  # fmt: skip
        print(f"<!-- point {pt}: {time.perf_counter() - t0:.0f} s -->", flush=True)


if __name__ == "__main__":
    main()
