"""Robustness of the elastoplastic sand law's collapse (SandConfig.model = "elastoplastic"):
deposits over φ, jittered starts and resolutions, and the profile loss over a 1° grid of φ.

Runs the a = 0.5 column of tests/test_sand_plastic_validation.py (L0 = 0.2 m, 1 s) and prints:
  - mean x and toe for φ = 25°..40° every 1° at 20 across, and the profile loss of each deposit
    against the φ = 30° deposit (profiles smoothed over two spacings, fitting.profiles);
  - the spread of mean x over four starts jittered by 1e-3 Δx at φ = 30°;
  - mean x at 20, 30 and 40 across (φ = 30°), from the lattice start and averaged over the four
    jittered starts;
  - the fit's profile loss (profiles at every 0.1 s, docs/fitting.md) on the 1° grid, from the
    lattice start and averaged over the four jittered starts, against the lattice run at 30°;
  - the RMS difference of the deposit profiles between the "numba" and "jax" backends;
and draws docs/validation/sand_plastic.png (deposits at 25°, 30°, 35°; mean x and the loss
against φ). Usage: python docs/validation/make_plastic_plots.py [--quick]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from fitting.observables import mean_distance, runout  # noqa: E402
from fitting.profiles import height_profile  # noqa: E402
from fitting.runs import PACKING, jittered  # noqa: E402
from jaxsand import load_scene  # noqa: E402
from jaxsand import rollout as ro  # noqa: E402
from jaxsand.core.errors import check  # noqa: E402
from jaxsand.core.state import SAND  # noqa: E402

HERE = Path(__file__).parent
L0, H0 = 0.2, 0.1


def column(phi: float, across: int = 20, backend: str = "jax", alpha=None, overrides=None):
    """The scene of the a = 0.5 collapse at ``phi`` [°] and ``across`` particles across, with the
    sand's artificial viscosity ``alpha`` (default: the scene default) and ``overrides``, a
    {section: {key: value}} merged into the scene's sections (e.g. {"domain": {"support": 4}})."""
    dx = L0 / across
    sand = {"friction_angle": phi} | ({} if alpha is None else {"artificial_viscosity": alpha})
    sections = {
        "domain": {"dim": 2, "lower": [0, 0], "upper": [3 * L0, 1.25 * H0], "spacing": dx},
        "time": {"duration": 1.0, "frame_every": 0.1},
        "sand": sand,
        "neighbors": {"backend": backend},
    }
    for name, values in (overrides or {}).items():
        sections[name] = sections.get(name, {}) | values
    body = [{"material": "sand", "shape": "box", "lower": [0, 0], "upper": [L0, H0]}]
    return load_scene(sections | {"body": body})


def deposit(phi: float, across: int = 20, backend: str = "jax", jitter_key=None, packing=None,
            alpha=None, overrides=None):  # fmt: skip
    """(final state, spacing, the profiles [F, B] at every 0.1 s) of the collapse at ``phi``
    [°] (``column``), from the lattice, or from the disordered packing ``packing`` (a random
    key, ``fitting.runs.PACKING``), either moved by 1e-3 spacing with ``jitter_key``."""
    dx = L0 / across
    scene, state = start(phi, across, backend, jitter_key, packing, alpha, overrides)
    s, nbrs, diag = ro.initialize_jit(state, scene.params, scene.cfg)
    frames = []
    for _ in range(scene.n_frames):
        s, nbrs, diag = ro.advance_jit(s, nbrs, scene.params, scene.cfg, scene.steps_per_frame)
        check(diag, scene.cfg)
        frames.append(profile(s, dx))
    return s, dx, np.stack(frames)


def start(phi: float, across: int = 20, backend: str = "jax", jitter_key=None, packing=None,
          alpha=None, overrides=None):  # fmt: skip
    """(scene, first state) of ``deposit``'s collapse, with the same arguments."""
    dx = L0 / across
    scene = column(phi, across, backend, alpha, overrides)
    state = scene.state
    if packing is not None:
        state = jittered(state, dx, PACKING, packing)
    if jitter_key is not None:
        state = jittered(state, dx, 1e-3, jitter_key)
    return scene, state


def saved_runs(results: Path, make) -> list[dict]:
    """The runs kept in the JSON file ``results``, with those that ``make`` (runs → runs) adds to
    them, unless the command line asks for ``--plot-only`` (a redraw from the file alone)."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--plot-only", action="store_true", help="redraw from the results file")
    plot_only = ap.parse_args().plot_only
    if plot_only and not results.exists():
        raise SystemExit(f"{results} does not exist: run without --plot-only to make its runs")
    runs = json.loads(results.read_text())["runs"] if results.exists() else []
    return runs if plot_only else make(runs)


def profile(s, dx):
    bins = jnp.arange(0.0, 3 * L0, 0.005) + 0.0025
    return np.asarray(height_profile(s.x, s.kind, s.mass, SAND, 1600.0, bins, 2 * dx))


def profile_loss(profiles: np.ndarray, target: np.ndarray) -> float:
    """The mean square of the profiles' difference in units of H0, over frames and bins."""
    return float(np.mean(((profiles - target) / H0) ** 2))


def monotone_about_minimum(values) -> bool:
    """Whether ``values`` fall strictly up to their minimum and rise strictly after it."""
    d = np.diff(np.asarray(values))
    i = int(np.argmin(values))
    return bool(np.all(d[:i] < 0) and np.all(d[i:] > 0))


def sand_x(s):
    return np.asarray(s.x, np.float64)[np.asarray(s.kind) == SAND]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="every 5°, no starts, no resolutions")
    args = ap.parse_args()
    phis = np.arange(25.0, 41.0, 5.0 if args.quick else 1.0)
    results = {}
    runs = {float(p): deposit(float(p)) for p in phis}
    _, dx, target_frames = runs[30.0]
    target = target_frames[-1]
    rows = []
    for p, (s, dx, frames) in runs.items():
        loss = profile_loss(frames[-1], target)
        rows.append((p, mean_distance(sand_x(s)), runout(sand_x(s), dx), loss,
                     profile_loss(frames, target_frames)))  # fmt: skip
        print(f"phi={p:4.1f} mean_x={rows[-1][1]:.4f} toe={rows[-1][2]:.4f} loss={loss:.3e} "
              f"loss over the frames={rows[-1][4]:.3e}")  # fmt: skip
    results["phi_grid"] = rows
    print("monotone about its minimum: the deposit's loss",
          monotone_about_minimum([r[3] for r in rows]), ", the loss over the frames",
          monotone_about_minimum([r[4] for r in rows]))  # fmt: skip
    slope = np.polyfit([r[0] for r in rows], [r[1] for r in rows], 1)[0]  # m per degree
    keys = jax.random.split(jax.random.PRNGKey(1), 4)
    jit_means = [mean_distance(sand_x(deposit(30.0, jitter_key=k)[0])) for k in keys]
    spread = float(np.std(jit_means))
    print(f"jittered mean_x at 30°: {jit_means}, sd {spread:.2e} m = {spread / abs(slope):.2f}°")
    results["jitter"] = {"mean_x": jit_means, "sd_deg": spread / abs(slope)}
    s_n, dx, _ = deposit(30.0, backend="numba")
    rms = float(np.sqrt(np.mean((profile(s_n, dx) - target) ** 2)))
    print(f"numba vs jax profile RMS {rms:.2e} m = {rms / dx:.3f} spacings")
    results["backends_rms_spacings"] = rms / dx
    if not args.quick:
        res, res_starts = {}, {}
        for n in (20, 30, 40):
            res[n] = mean_distance(sand_x(deposit(30.0, across=n)[0]))
            means = [mean_distance(sand_x(deposit(30.0, across=n, jitter_key=k)[0]))
                     for k in keys]  # fmt: skip
            res_starts[n] = (float(np.mean(means)), float(np.std(means, ddof=1) / 2.0))
            print(f"across={n} mean_x={res[n]:.4f} ({(res[n] - res[20]) / abs(slope):+.2f}°); "
                  f"over the four starts {res_starts[n][0]:.5f} ± {res_starts[n][1]:.5f} "
                  f"({(res_starts[n][0] - res_starts[20][0]) / abs(slope):+.2f}°)")  # fmt: skip
        results["resolution_mean_x"] = res
        results["resolution_mean_x_four_starts"] = res_starts
        averaged = []
        for p in runs:
            losses = [profile_loss(deposit(p, jitter_key=k)[2], target_frames) for k in keys]
            averaged.append((p, float(np.mean(losses)), float(np.std(losses, ddof=1) / 2.0)))
            print(f"phi={p:4.1f} the loss over the frames, four starts: {averaged[-1][1]:.3e} "
                  f"± {averaged[-1][2]:.1e}")  # fmt: skip
        print("monotone about its minimum, over four starts:",
              monotone_about_minimum([a[1] for a in averaged]))  # fmt: skip
        results["phi_grid_loss_four_starts"] = averaged
    results["mean_x_per_degree"] = slope
    (HERE / "sand_plastic_results.json").write_text(json.dumps(results, indent=1))

    fig, axes = plt.subplots(2, 2, figsize=(11, 5.5))
    for ax, p in zip(axes[0], (25.0, 35.0), strict=True):
        s, dx, _ = runs[p]
        x = sand_x(s)
        ax.scatter(x[:, 0], x[:, 1], s=3, c="tan")
        ax.add_patch(plt.Rectangle((0, 0), L0, H0, fill=False, ls="--", color="k"))
        ax.set_aspect("equal")
        ax.set_title(f"φ = {p:.0f}°, deposit at 1 s (20 across)")
    ax = axes[1, 0]
    ax.plot([r[0] for r in rows], [r[1] for r in rows], "o-")
    ax.set_xlabel("φ [°]")
    ax.set_ylabel("mean x of the deposit [m]")
    ax = axes[1, 1]
    ax.semilogy([r[0] for r in rows], [max(r[3], 1e-12) for r in rows], "o-",
                label="the deposit at 1 s, lattice start")  # fmt: skip
    ax.semilogy([r[0] for r in rows], [max(r[4], 1e-12) for r in rows], "s-",
                label="profiles every 0.1 s (the fit's), lattice start")  # fmt: skip
    if "phi_grid_loss_four_starts" in results:
        a = np.array(results["phi_grid_loss_four_starts"])
        ax.errorbar(a[:, 0], a[:, 1], yerr=a[:, 2], fmt="^-", capsize=2,
                    label="the fit's, mean of four jittered starts")  # fmt: skip
    ax.set_xlabel("φ [°]")
    ax.set_ylabel("profile loss against φ = 30°")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(HERE / "sand_plastic.png", dpi=90)


if __name__ == "__main__":
    main()
