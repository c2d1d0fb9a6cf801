"""The ``jaxsand`` console script: ``run`` and ``render`` (``jaxsand.cli``), ``fit`` and ``sweep``.

    jaxsand fit SCENE.toml --target DIR_OR_CSV --params friction_angle,cohesion
                [--init name=value ...] [-o FIT]
    jaxsand sweep SCENE.toml --grid friction_angle=25:40:4 --grid cohesion=0:500:4 [-o SWEEP]

``fit`` starts from the scene file's values (or ``--init``), compares the height profile of each
material (and of the water porous sand holds) at every target time (a ``jaxsand run`` output
folder or a CSV of measured profiles, ``fitting.targets``) and writes FIT/result.json
``{"params", "std", "std_starts", "loss", ...}`` in the scene file's units, FIT/loss.png and
FIT/profiles.png; the std counts the misfit and the scatter of runs at the result from
``--std-starts`` jittered starts (``fitting.calibrate``); with ``--packings K`` every parameter
set runs from K disordered packings and the fit takes the mean of their losses
(``fitting.problem``). ``sweep`` runs the scene once per set of
its grid (``fitting.sweep``), writes SWEEP/sweep.csv (one row per set: the parameters, the runout,
the centroid and the final height of the sand, or of the water in a scene without sand) and
SWEEP/heatmap.png. Bad input exits with status 1 and a one-line message.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxsand import cli as base
from jaxsand.core.errors import SimulationError
from jaxsand.core.state import SAND, WATER
from jaxsand.scene import SceneError, load_scene

from . import parameters as fp
from .calibrate import GRADIENTS, OPTIMIZERS, calibrate, make_optimizer
from .plots import plot_loss, plot_profiles, plot_sweep
from .problem import (
    check_run,
    checked,
    densities_of,
    loss,
    make_problem,
    profile_grid,
    residuals,
    start_replicates,
)
from .profiles import centroid, smooth_runout
from .runs import PACKING, check_frames, frames, packings
from .sweep import grid, parse_range, sweep
from .targets import from_csv, from_run


def _add_commands(sub) -> None:
    fit = sub.add_parser("fit", help="fit material parameters of a scene to target profiles")
    fit.add_argument("scene", help="scene TOML file (2D)")
    fit.add_argument("--target", required=True, help="a jaxsand run folder or a profiles CSV")
    fit.add_argument(
        "--params", required=True, help="e.g. friction_angle,cohesion (and permeability)"
    )
    fit.add_argument(
        "--init",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="start value in the scene file's units (default: the scene's)",
    )
    fit.add_argument(
        "--start-grid",
        action="append",
        default=[],
        metavar="NAME=LOW:HIGH:COUNT",
        help="start from the best point of a coarse vmapped sweep of the loss "
        "over this grid (parameters not gridded start at their start value)",
    )
    fit.add_argument("-o", "--out", default="fit", help="output folder (default: ./fit)")
    fit.add_argument("--steps", type=int, default=40, help="most optimiser steps (40)")
    fit.add_argument(
        "--optimizer",
        choices=OPTIMIZERS,
        default="gauss-newton",
        help="Gauss-Newton (default: damped, on the residuals' Jacobian) or Adam",
    )
    fit.add_argument("--lr", type=float, default=0.1, help="Adam's first step size (0.1)")
    fit.add_argument(
        "--gradient",
        choices=GRADIENTS,
        default="secant",
        help="secant (default: the loss's slope over ±1° of φ, ±10 %% of c (at least ±20 Pa) "
        "and of κ, from a batch of perturbed runs), forward mode or reverse mode (exact "
        "derivatives: the slope of a collapse's roughness)",
    )
    fit.add_argument(
        "--std-starts",
        type=int,
        default=None,
        metavar="K",
        help="runs at the result from K starts jittered by 1e-3 spacing, whose scatter the std "
        "adds to the misfit's (8, or 0 with --packings; 0: the misfit's alone)",
    )
    fit.add_argument(
        "--packings",
        type=int,
        default=0,
        metavar="K",
        help="run every parameter set from K disordered packings of the scene's particles "
        "(each moved by up to 0.25 spacing) and fit the mean of their losses, which has none "
        "of the square lattice's steps along φ, at K times the runs (0: the scene's lattice)",
    )
    fit.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    sw = sub.add_parser("sweep", help="run a scene over a grid of parameter values")
    sw.add_argument("scene", help="scene TOML file")
    sw.add_argument("--grid", action="append", required=True, metavar="NAME=LOW:HIGH:COUNT")
    sw.add_argument("-o", "--out", default="sweep", help="output folder (default: ./sweep)")
    sw.add_argument("--chunk", type=int, default=None, help="sets per vmapped batch (all)")
    sw.add_argument(
        "--packings",
        type=int,
        default=0,
        metavar="K",
        help="run every set from K disordered packings of the scene's particles (each moved by "
        "up to 0.25 spacing) and write the mean of their measures, which has none of the square "
        "lattice's steps along φ, at K times the runs (0: the scene's lattice)",
    )
    sw.add_argument("-q", "--quiet", action="store_true", help="no progress")  # fmt: skip


def _fail(message: str) -> int:
    print(f"jaxsand: error: {message}", file=sys.stderr)
    return 1


def _starts(parameters, scene, given: list[str]) -> dict[str, float]:
    """The start values: the scene's, overridden by NAME=VALUE entries of ``given``."""
    init = {p.name: p.value(scene.params) for p in parameters}
    for item in given:
        name, sep, value = item.partition("=")
        if not sep or name not in init:
            raise ValueError(f"--init {item!r}: write NAME=VALUE with NAME one of {list(init)}")
        try:
            init[name] = float(value)
        except ValueError:
            raise ValueError(f"--init {item!r}: VALUE must be a number") from None
    return init


def _start_grid(parameters, init: dict[str, float], ranges: list[str]) -> np.ndarray:
    """The start sets [S, P] of the grid of ``ranges`` (the parameters not gridded at ``init``);
    a range over a parameter not fitted, or outside a transform's domain, is a ValueError."""
    axes = dict(parse_range(r) for r in ranges)
    names = [p.name for p in parameters]
    unknown = [n for n in axes if n not in names]
    if unknown:
        raise ValueError(f"--start-grid over {unknown}, which are not among --params {names}")
    sets = grid({n: axes.get(n, [init[n]]) for n in names})
    for p in parameters:
        for v in sets[p.name]:
            p.transform.check(p.name, float(v))
    return np.stack([sets[n] for n in names], axis=1)


def _best_start(problem, starts: np.ndarray, quiet: bool) -> dict[str, float]:
    """The row of ``starts`` [S, P] with the lowest loss, from one vmapped sweep of the loss."""
    losses = sweep(lambda v: loss(problem, v), starts)
    best = int(np.nanargmin(losses))
    start = dict(zip([p.name for p in problem.parameters], starts[best].tolist(), strict=True))
    if not quiet:
        print(f"start grid: {len(starts)} sets, best {start} (loss {losses[best]:.3g})")
    return start


def _target(path: str, scene):
    bins, width = profile_grid(scene)
    p = Path(path)
    if p.is_dir():
        return from_run(p, bins, width, densities_of(scene))
    if p.is_file():
        return from_csv(p, bins, width)
    raise ValueError(f"target {path!r} is neither a run's output folder nor a CSV file")


def _check_packings(count: int) -> None:
    """A ValueError unless ``--packings`` is 0 or at least 2."""
    if count == 1 or count < 0:
        raise ValueError(f"--packings must be 0 or at least 2, got {count}")


def _std_starts(std_starts: int | None, packings: int) -> int:
    """The jittered starts of the std (``--std-starts``): 8 by default, 0 with ``--packings``;
    a ValueError for a count of 1 or below 0, or for both given."""
    _check_packings(packings)
    if std_starts is None:
        return 0 if packings else 8
    if std_starts == 1 or std_starts < 0:
        raise ValueError(f"--std-starts must be 0 or at least 2, got {std_starts}")
    if std_starts and packings:
        raise ValueError(
            "--std-starts jitters the one start of the scene; with --packings the fit runs "
            "from several starts already (leave --std-starts out, or set it to 0)"
        )
    return std_starts


def fit(args: argparse.Namespace) -> int:
    """``jaxsand fit``; returns the exit status."""
    try:
        std_starts = _std_starts(args.std_starts, args.packings)
        scene = load_scene(args.scene)
        parameters = fp.lookup(args.params)
        init = _starts(parameters, scene, args.init)
        target = _target(args.target, scene)
        if args.packings:
            problem = make_problem(scene, parameters, target, args.packings, PACKING)
        else:
            problem = make_problem(scene, parameters, target)
        for p in parameters:
            p.transform.check(p.name, init[p.name])
        starts = _start_grid(parameters, init, args.start_grid) if args.start_grid else None
        problem = checked(problem, [init[p.name] for p in parameters])
        replicates = start_replicates(problem, std_starts) if std_starts else None
        if starts is not None:
            init = _best_start(problem, starts, quiet=args.quiet)
    except (SceneError, ValueError, SimulationError) as e:
        return _fail(str(e))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        result = calibrate(
            lambda v: residuals(problem, v),
            parameters,
            init,
            optimizer=make_optimizer(args.optimizer, args.lr, args.steps, 1.0),
            max_steps=args.steps,
            gradient=args.gradient,
            n_independent=problem.n_independent,
            replicates=replicates,
            progress=not args.quiet,
            diagnose=lambda values: check_run(problem, [values[p.name] for p in parameters]),
        )
    except SimulationError as e:
        return _fail(str(e))
    summary = {
        "params": result.values,
        "std": result.std,
        "std_starts": result.std_starts,
        "loss": result.loss,
        "units": {p.name: p.unit for p in parameters},
        "init": init,
        "path": result.path,
        "steps": result.steps,
        "converged": result.converged,
        "skipped": result.skipped,
        "optimizer": args.optimizer,
        "gradient": args.gradient,
        "target": problem.target.source,
        "wall_s": result.wall_s,
    }
    (out / "result.json").write_text(json.dumps(summary, indent=2) + "\n")
    shape = problem.target.profiles.shape  # the mean over the starts of their residuals
    fitted = problem.target.profiles + problem.scale * result.residuals.reshape(
        (problem.starts, *shape)
    ).mean(axis=0)
    plot_loss(result, out / "loss.png")
    plot_profiles(problem.target, fitted, out / "profiles.png", result.values)
    shown = ", ".join(
        f"{p.name} = {result.values[p.name]:.4g} ± {result.std[p.name]:.2g} {p.unit}"
        for p in parameters
    )
    print(f"{shown} (loss {min(result.loss):.3g}, {result.steps} steps, {result.wall_s:.0f} s)")
    print(f"wrote {out / 'result.json'}, {out / 'loss.png'}, {out / 'profiles.png'}")
    return 0


def observables(scene, values, parameters, starts=None) -> dict[str, jnp.ndarray]:
    """The sweep's measures of the scene's run to its duration with ``parameters`` at
    ``values`` [P]: the smooth runout, the centroid's x and the largest height of the sand (or
    of the water in a scene without sand) at the end [m]; with ``starts`` (stacked States
    [K, ...]), the mean of each measure over the runs from them."""
    kind = SAND if np.any(np.asarray(scene.state.kind) == SAND) else WATER
    n = scene.n_frames * scene.steps_per_frame
    params = fp.apply(scene.params, parameters, values)
    up = scene.cfg.dim - 1

    def measures(state):
        fr = frames(scene, params, n, n, state)
        x, k, m = fr.x[-1], fr.kind[-1], fr.mass[-1]
        top = jnp.max(jnp.where(k == kind, x[:, up], -jnp.inf)) + 0.5 * scene.cfg.spacing
        return {
            "runout": smooth_runout(x, k, kind, scene.cfg.spacing) + 0.5 * scene.cfg.spacing,
            "centroid_x": centroid(x, k, m, kind)[0],
            "height": top - scene.cfg.lower[up],
        }

    if starts is None:
        return measures(scene.state)
    return {name: jnp.mean(v) for name, v in jax.lax.map(measures, starts).items()}


def _packing_starts(scene, count: int):
    """The stacked States [K, ...] of ``count`` packings of the scene (``fitting.runs.packings``),
    or None for 0; a ValueError for 1 or a negative count."""
    _check_packings(count)
    if not count:
        return None
    states = packings(scene.state, scene.cfg.spacing, count)
    return jax.tree.map(lambda *a: jnp.stack(a), *states)


def sweep_command(args: argparse.Namespace) -> int:
    """``jaxsand sweep``; returns the exit status."""
    try:
        scene = load_scene(args.scene)
        axes = dict(parse_range(g) for g in args.grid)
        if len(axes) != len(args.grid):
            raise ValueError("a parameter is given two --grid ranges")
        parameters = fp.lookup(list(axes))
        fp.check_scene(parameters, scene)
        for p in parameters:
            lo, hi = float(axes[p.name].min()), float(axes[p.name].max())
            if p.name == "friction_angle" and not 0.0 < lo <= hi < 90.0:
                raise ValueError(f"friction_angle must stay in (0, 90) degrees, got {lo:g}:{hi:g}")
            if lo < 0.0:
                raise ValueError(f"{p.name} must be >= 0, got {lo:g}")
        starts = _packing_starts(scene, args.packings)
    except (SceneError, ValueError) as e:
        return _fail(str(e))
    sets = grid(axes)
    names = list(axes)
    values = np.stack([sets[n] for n in names], axis=1)

    def show(done, total):
        if not args.quiet:
            print(f"sweep: {done}/{total} sets", flush=True)

    result = sweep(lambda v: observables(scene, v, parameters, starts), values, args.chunk,
                   progress=show)  # fmt: skip
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    measures = list(result)
    with open(out / "sweep.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [f"{n} [{fp.PARAMETERS[n].unit}]" for n in names] + [f"{m} [m]" for m in measures]
        )
        for i in range(len(values)):
            w.writerow([f"{v:.6g}" for v in values[i]] + [f"{result[m][i]:.6g}" for m in measures])
    plot_sweep(axes, result["runout"], out / "heatmap.png", "runout [m]")
    print(f"wrote {out / 'sweep.csv'}, {out / 'heatmap.png'} ({len(values)} sets)")
    failed = np.flatnonzero(~np.isfinite(np.asarray(result["runout"])))
    if failed.size:
        first = values[failed[0]]
        shown = ", ".join(f"{n} = {v:.4g}" for n, v in zip(names, first, strict=True))
        n = scene.n_frames * scene.steps_per_frame
        params = fp.apply(scene.params, parameters, first)
        count = args.packings or 1
        try:
            for k in range(count):
                state = None if starts is None else jax.tree.map(lambda a, k=k: a[k], starts)
                at = f", packing {k}" if starts is not None else ""
                check_frames(scene, params, n, n, state, f"the sweep's run at {shown}{at}")
        except SimulationError as e:
            return _fail(f"{failed.size} of {len(values)} sets have NaN rows in sweep.csv: {e}")
        return _fail(f"{failed.size} of {len(values)} sets have NaN rows in sweep.csv (the "
                     f"first at {shown}), though the run there raises no flag")  # fmt: skip
    return 0


def host_devices() -> None:
    """Make one jax device of each CPU core (``fitting.sweep``: a sweep, or the secant runs of a
    fit, on a CPU run each device's share of the batch on its own core), unless XLA_FLAGS
    already sets their number.
    Takes effect only before jax starts, as in the console script."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        count = f"--xla_force_host_platform_device_count={os.cpu_count() or 1}"
        os.environ["XLA_FLAGS"] = f"{flags} {count}".strip()


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``jaxsand`` console script."""
    parser, sub = base.parser()
    _add_commands(sub)
    args = parser.parse_args(argv)
    if args.command in ("sweep", "fit"):
        host_devices()
    if args.command == "fit":
        return fit(args)
    if args.command == "sweep":
        return sweep_command(args)
    return base.dispatch(args)
