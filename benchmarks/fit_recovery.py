"""Synthetic recovery of φ and c by ``fitting.calibrate`` (one at a time and jointly, targets at the
fit's resolution and at 1.5 times it), the secant check of the fit's loss, and the wall time of a
joint ``jaxsand fit`` of the ≥ 1,000-particle column.

The scene is examples/sand_column_fit_2d.toml at ``--spacing`` (the CLI case at its own 0.0043 m,
1058 particles). A target is the run at the true values (φ 32°, c 80 Pa), its height profiles at
0.1, 0.2, 0.3 and 0.4 s; the fit starts 8° and 30–50 % off. Prints one row per case: the start,
the fitted value ± the Gauss–Newton std (with the scatter of ``--std-starts`` jittered runs at
the result, ``fitting.calibrate``), the error, the error in stds, the steps and the wall time.

    python benchmarks/fit_recovery.py --spacing 0.01 --optimizer gauss-newton
    python benchmarks/fit_recovery.py --cli      # the wall time of `jaxsand fit` (acceptance b)
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

EXAMPLE = Path(__file__).parent.parent / "examples" / "sand_column_fit_2d.toml"
TRUE = {"friction_angle": 32.0, "cohesion": 80.0}
CASES = {  # name: (fitted parameters, start values, the others at their true values)
    "phi": (("friction_angle",), {"friction_angle": 24.0}),
    "c": (("cohesion",), {"cohesion": 120.0}),
    "joint": (("friction_angle", "cohesion"), {"friction_angle": 24.0, "cohesion": 112.0}),
}


def scene_text(spacing: float | None, values: dict) -> str:
    text = EXAMPLE.read_text()
    if spacing is not None:
        text = text.replace("spacing = 0.0043", f"spacing = {spacing:g}")
    text = text.replace("friction_angle = 30.0", f"friction_angle = {values['friction_angle']:g}")
    return text.replace("cohesion = 50.0", f"cohesion = {values['cohesion']:g}")


def make_target(spacing, folder: Path) -> Path:
    from jaxsand import driver, load_scene

    folder.mkdir(parents=True, exist_ok=True)
    toml = folder / "truth.toml"
    toml.write_text(scene_text(spacing, TRUE).replace("preview = true", "preview = false"))
    driver.simulate(load_scene(toml), folder / "target", progress=False)
    return folder / "target"


def recover(case, spacing, ratio, optimizer, gradient, steps: int, folder, std_starts: int = 8):
    from fitting import parameters as fp
    from fitting.calibrate import calibrate, make_optimizer
    from fitting.problem import (
        checked,
        densities_of,
        make_problem,
        profile_grid,
        residuals,
        start_replicates,
    )
    from fitting.targets import from_run
    from jaxsand import load_scene

    names, start = CASES[case]
    target_dir = make_target(spacing / ratio, folder / f"{case}_{ratio:g}")
    toml = folder / f"{case}_{ratio:g}" / "fit.toml"
    toml.write_text(scene_text(spacing, {**TRUE, **start}))
    scene = load_scene(toml)
    bins, width = profile_grid(scene)
    params = fp.lookup(names)
    problem = make_problem(scene, params, from_run(target_dir, bins, width, densities_of(scene)))
    problem = checked(problem, [start[n] for n in names])
    replicates = start_replicates(problem, std_starts) if std_starts else None
    fit = calibrate(lambda v: residuals(problem, v), params, start, max_steps=steps,
                    optimizer=make_optimizer(optimizer, 0.1, steps, 1.0), gradient=gradient,
                    n_independent=problem.n_independent, replicates=replicates,
                    progress=False)  # fmt: skip
    rows = []
    for n in names:
        err = fit.values[n] - TRUE[n]
        rows.append((case, f"{ratio:g}x", n, start[n], TRUE[n], fit.values[n], fit.std[n], err,
                     abs(err) / max(fit.std[n], 1e-12), fit.steps, fit.wall_s))  # fmt: skip
    return rows


def _secant_rows(label: str, problem, names, at, n_starts: int) -> None:
    """``secants``' rows for one column: ``problem`` at the values ``at`` of ``names``."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from fitting.calibrate import loss_and_gradient
    from fitting.problem import loss, residuals
    from fitting.runs import jittered

    params, scene = problem.parameters, problem.scene
    values = jnp.asarray(at, jnp.float32)
    u = jnp.stack([p.transform.inverse(v) for p, v in zip(params, values, strict=True)])
    _, grad_u, _, _ = loss_and_gradient(lambda v: residuals(problem, v), params, "secant")(u)
    dv_du = [jax.grad(p.transform.forward)(u[i]) for i, p in enumerate(params)]
    fit = np.asarray(grad_u) / np.asarray(dv_du)
    reverse = np.asarray(jax.jit(jax.grad(lambda v: loss(problem, v)))(values))
    loss_from = jax.jit(
        lambda v, state: loss(problem._replace(scene=scene._replace(state=state)), v)
    )
    keys = jax.random.split(jax.random.PRNGKey(0), n_starts)
    starts = [jittered(scene.state, scene.cfg.spacing, 1e-3, k) for k in keys]
    for i, name in enumerate(names):
        step = float(params[i].secant_half_step(at[i]))
        e = jnp.zeros(len(names)).at[i].set(step)
        sec = np.array([(float(loss_from(values + e, st)) - float(loss_from(values - e, st)))
                        / (2 * step) for st in starts])  # fmt: skip
        ref = sec.mean()
        print(f"| {label} | {name} | {at[i]:g} | {fit[i]:.4g} | {reverse[i]:.4g} | "
              f"{ref:.4g} (±{step:g}) | {sec.min():.3g} to {sec.max():.3g} | "
              f"{fit[i] / ref:.2f} | {reverse[i] / ref:.2f} |", flush=True)  # fmt: skip


def secants(spacing: float, folder: Path, n_starts: int = 4):
    """The sand-model issue's secant check on the fit's own scenes, at the joint case's start: φ
    on a dry column (c = 0), then φ and c on the cohesive one (c = 80 Pa). For each parameter the
    derivative of the fit's loss that ``calibrate`` returns (``gradient="secant"``: the loss's
    central secant over ± each parameter's ``secant_half_step``, carried to the scene's units)
    and the plain reverse-mode derivative, both from the scene's own start, against the reference:
    the central secant of the loss over the same steps (±1° of φ; ±10 % of c, ±20 Pa below 200
    Pa), averaged over ``n_starts`` starts jittered by 1e-3 spacing (``fitting.runs.jittered``)."""
    from fitting import parameters as fp
    from fitting.problem import checked, densities_of, make_problem, profile_grid
    from fitting.targets import from_run
    from jaxsand import driver, load_scene

    start = CASES["joint"][1]
    print("| column | parameter | at | fit's gradient (secant) | "
          "reverse mode | reference (secant, mean of starts) | spread of the starts' secants "
          "| fit / reference | reverse / reference |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for label, c_true, c_start in (
        ("dry", 0.0, 0.0),
        ("cohesive", TRUE["cohesion"], start["cohesion"]),
    ):
        true = {**TRUE, "cohesion": c_true}
        sub = folder / f"secant_{label}"
        sub.mkdir(parents=True, exist_ok=True)
        (sub / "truth.toml").write_text(
            scene_text(spacing, true).replace("preview = true", "preview = false")
        )
        driver.simulate(load_scene(sub / "truth.toml"), sub / "target", progress=False)
        toml = sub / "fit.toml"
        toml.write_text(
            scene_text(spacing, {"friction_angle": start["friction_angle"], "cohesion": c_start})
        )
        scene = load_scene(toml)
        bins, width = profile_grid(scene)
        names = ("friction_angle", "cohesion") if c_start else ("friction_angle",)
        params = fp.lookup(names)
        at = [start["friction_angle"], c_start][: len(names)]
        problem = make_problem(
            scene, params, from_run(sub / "target", bins, width, densities_of(scene))
        )
        _secant_rows(label, checked(problem, at), names, at, n_starts)


def cli_time(optimizer: str, gradient: str, steps: int, folder: Path) -> None:
    """`jaxsand fit` of φ and c jointly on the 1058-particle column from 30 % off."""
    target_dir = make_target(None, folder / "cli")
    start = {"friction_angle": TRUE["friction_angle"] * 0.7, "cohesion": TRUE["cohesion"] * 1.3}
    toml = folder / "cli" / "fit.toml"
    toml.write_text(scene_text(None, {**TRUE, **start}))
    jaxsand = str(Path(sys.executable).with_name("jaxsand"))
    cmd = [jaxsand, "fit", str(toml), "--target", str(target_dir), "--params",
           "friction_angle,cohesion", "--optimizer", optimizer, "--gradient", gradient,
           "--steps", str(steps), "-q",
           "-o", str(folder / "cli" / "fit")]  # fmt: skip
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    print(proc.stdout.strip(), proc.stderr.strip()[-2000:])
    result = json.loads((folder / "cli" / "fit" / "result.json").read_text())
    for step, (values, loss) in enumerate(zip(result["path"], result["loss"], strict=True)):
        print(f"step {step}: " + ", ".join(f"{n} {v:.4f}" for n, v in values.items())
              + f", loss {loss:.3g}")  # fmt: skip
    print(f"jaxsand fit ({optimizer}, {gradient}, 1058 particles, from {start}): wall {wall:.0f} s")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--spacing", type=float, default=0.01)
    ap.add_argument("--optimizer", default="gauss-newton")
    ap.add_argument("--steps", type=int, default=15)
    ap.add_argument("--gradient", default="forward")
    ap.add_argument("--cases", default="phi,c,joint")
    ap.add_argument("--ratios", default="1,1.5")
    ap.add_argument(
        "--std-starts",
        type=int,
        default=8,
        help="jittered runs at the result whose scatter the std adds (0: none)",
    )
    ap.add_argument("--secants", action="store_true", help="only the secant check")
    ap.add_argument("--cli", action="store_true", help="only the wall time of `jaxsand fit`")
    args = ap.parse_args()
    folder = Path(tempfile.mkdtemp())
    if args.cli:
        return cli_time(args.optimizer, args.gradient, args.steps, folder)
    if args.secants:
        return secants(args.spacing, folder)
    print(
        f"spacing {args.spacing} m, {args.optimizer} on {args.gradient} gradients, at most "
        f"{args.steps} steps"
    )
    print("| case | target | parameter | start | true | fitted | std | error | error/std | "
          "steps | wall [s] |\n|---|---|---|---|---|---|---|---|---|---|---|")  # fmt: skip
    for case in args.cases.split(","):
        for ratio in (float(r) for r in args.ratios.split(",")):
            for r in recover(case, args.spacing, ratio, args.optimizer, args.gradient,
                             args.steps, folder, args.std_starts):  # fmt: skip
                print("| " + " | ".join(f"{v:.4g}" if isinstance(v, float) else str(v)
                                        for v in r) + " |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
