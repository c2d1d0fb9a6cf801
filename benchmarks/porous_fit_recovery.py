"""Synthetic recovery of permeability κ, alone and jointly with φ and c, on the porous scene
examples/sand_water_fit_2d.toml (a column of dry sand slumping into a pool and drinking from it;
160 particles at its 0.01 m).

A target is the run at the true values (φ 32°, c 80 Pa, κ 1e-9 m²) at ``--ratios`` times the
fit's resolution, its profiles of sand, water and absorbed water at 0.1–0.4 s; the fit starts 8°,
40 % and 3× off, Gauss–Newton on ``--gradient`` derivatives. Prints one row per parameter: the
start, the fitted value ± the Gauss–Newton std, the error, the steps and the wall time.

    python benchmarks/porous_fit_recovery.py                       # κ alone and joint, 1x and 1.5x
    python benchmarks/porous_fit_recovery.py --cases joint --ratios 1.5
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

EXAMPLE = Path(__file__).parent.parent / "examples" / "sand_water_fit_2d.toml"
TRUE = {"friction_angle": 32.0, "cohesion": 80.0, "permeability": 1.0e-9}
START = {"friction_angle": 24.0, "cohesion": 112.0, "permeability": 3.0e-9}
CASES = {"k": ("permeability",), "joint": ("friction_angle", "cohesion", "permeability")}


def scene_text(spacing: float, values: dict) -> str:
    text = EXAMPLE.read_text().replace("preview = true", "preview = false")
    text = text.replace("spacing = 0.01", f"spacing = {spacing:g}")
    text = text.replace("friction_angle = 30.0", f"friction_angle = {values['friction_angle']:g}")
    text = text.replace("cohesion = 50.0 ", f"cohesion = {values['cohesion']:g} ")
    return text.replace("permeability = 1.0e-9", f"permeability = {values['permeability']:g}")


def recover(case: str, ratio: float, gradient: str, steps: int, folder: Path) -> list[tuple]:
    from fitting import parameters as fp
    from fitting.calibrate import calibrate, make_optimizer
    from fitting.problem import checked, densities_of, make_problem, profile_grid, residuals
    from fitting.targets import from_run
    from jaxsand import driver, load_scene

    names = CASES[case]
    sub = folder / f"{case}_{ratio:g}"
    sub.mkdir(parents=True, exist_ok=True)
    (sub / "truth.toml").write_text(scene_text(0.01 / ratio, TRUE))
    driver.simulate(load_scene(sub / "truth.toml"), sub / "target", progress=False)
    start = {**TRUE, **{n: START[n] for n in names}}
    (sub / "fit.toml").write_text(scene_text(0.01, start))
    scene = load_scene(sub / "fit.toml")
    bins, width = profile_grid(scene)
    params = fp.lookup(names)
    target = from_run(sub / "target", bins, width, densities_of(scene))
    problem = checked(make_problem(scene, params, target), [start[n] for n in names])
    fit = calibrate(lambda v: residuals(problem, v), params, {n: start[n] for n in names},
                    optimizer=make_optimizer("gauss-newton", 0.1, steps, 1.0), max_steps=steps,
                    gradient=gradient, n_independent=problem.n_independent,
                    progress=False)  # fmt: skip
    return [(case, f"{ratio:g}x", n, start[n], TRUE[n], fit.values[n], fit.std[n],
             fit.values[n] / TRUE[n] - 1.0, fit.steps, fit.wall_s) for n in names]  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="k,joint", help="k (κ alone), joint (φ, c, κ)")
    ap.add_argument("--ratios", default="1,1.5", help="target resolution / fit resolution")
    ap.add_argument("--gradient", default="secant", choices=("forward", "secant", "reverse"))
    ap.add_argument("--steps", type=int, default=25)
    args = ap.parse_args()
    print("| case | target | parameter | start | true | fitted | std | error | steps | wall [s] |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for case in args.cases.split(","):
            for ratio in (float(r) for r in args.ratios.split(",")):
                for row in recover(case, ratio, args.gradient, args.steps, Path(tmp)):
                    c, t, n, s, true, v, sd, err, k, wall = row
                    print(f"| {c} | {t} | {n} | {s:.4g} | {true:.4g} | {v:.5g} | {sd:.2g} | "
                          f"{100 * err:+.2f} % | {k} | {wall:.0f} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
