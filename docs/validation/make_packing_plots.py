"""The elastoplastic collapse of make_plastic_plots.py from disordered packings instead of the
square lattice: the sand-model issue's robustness checks on the mean of four packings.

A collapse from the square lattice fails along the lattice's rows where the slip planes come
near them, so its deposit changes with φ in steps (the profile loss against the 30° deposit
dips at 32° → 34° and 38° → 39° at 20 across, at 36° → 37° and 38° → 39° at 40 across, from
every start jittered by 1e-3 spacing alike). Each packing here is the lattice with every particle
moved by up to ±0.25 spacing (``fitting.runs.packings``); the model's prediction is the mean of
the four packings' profiles. Prints and writes to sand_packings_results.json:
  - the fit's profile loss (profiles at every 0.1 s to 1 s) on the 1° grid of φ, 25°–40°, at
    20 across: of the mean profiles against the mean profiles at 30°, and each packing's own
    against its own 30° run, and whether each is monotone on each side of its minimum;
  - mean x of the four packings' deposits on that grid, and its slope [m per degree];
  - mean x at 30° at 20, 30 and 40 across (mean and standard error over the packings);
  - the four packings each moved by 1e-3 spacing with four keys: the spread of the mean of their
    mean x, and the RMS difference of their mean deposit profiles;
and draws docs/validation/sand_packings.png. About 15 minutes on two cores.
Usage: python docs/validation/make_packing_plots.py [--plot-only]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from make_plastic_plots import (  # noqa: E402
    deposit,
    monotone_about_minimum,
    profile_loss,
    sand_x,
)

from fitting.observables import mean_distance  # noqa: E402

HERE = Path(__file__).parent
PACKINGS = 4
PACKING_SEED = 0


def ensemble(phi: float, across: int = 20, jitter_key=None):
    """(mean x [K], profiles [K, F, B], spacing) of the collapse at ``phi`` from the
    ``PACKINGS`` packings."""
    keys = jax.random.split(jax.random.PRNGKey(PACKING_SEED), PACKINGS)
    runs = [deposit(phi, across, jitter_key=jitter_key, packing=k) for k in keys]
    means = np.array([mean_distance(sand_x(s)) for s, _, _ in runs])
    return means, np.stack([p for _, _, p in runs]), runs[0][1]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--plot-only", action="store_true",
                    help="redraw the figure from sand_packings_results.json")  # fmt: skip
    if ap.parse_args().plot_only:
        plot(json.loads((HERE / "sand_packings_results.json").read_text()))
        return
    phis = [float(p) for p in range(25, 41)]
    grid = {p: ensemble(p) for p in phis}
    for p in phis:
        print(f"phi={p:4.1f} mean x of the packings {np.round(grid[p][0], 5)}", flush=True)
    target = grid[30.0][1]
    mean_loss = [profile_loss(grid[p][1].mean(axis=0), target.mean(axis=0)) for p in phis]
    own = np.array([[profile_loss(grid[p][1][k], target[k]) for p in phis]
                    for k in range(PACKINGS)])  # fmt: skip
    mean_x = [float(grid[p][0].mean()) for p in phis]
    slope = float(np.polyfit(phis, mean_x, 1)[0])
    results = {
        "phi": phis,
        "loss_of_mean_profiles": mean_loss,
        "monotone_mean_profiles": monotone_about_minimum(mean_loss),
        "loss_each_packing": own.tolist(),
        "monotone_each_packing": [monotone_about_minimum(r) for r in own],
        "mean_x": mean_x,
        "mean_x_se": [float(grid[p][0].std(ddof=1) / np.sqrt(PACKINGS)) for p in phis],
        "mean_x_per_degree": slope,
    }
    print("the loss of the mean profiles:", np.array2string(np.array(mean_loss), precision=2),
          "monotone about its minimum:", results["monotone_mean_profiles"])  # fmt: skip
    print("each packing alone, monotone:", results["monotone_each_packing"])
    print(f"mean x falls by {-slope * 1e3:.3f} mm per degree")

    res = {20: grid[30.0][0]}
    for n in (30, 40):
        res[n] = ensemble(30.0, across=n)[0]
    results["resolution"] = {
        str(n): {"mean_x": float(m.mean()), "se": float(m.std(ddof=1) / np.sqrt(len(m))),
                 "deg_from_20": float((m.mean() - res[20].mean()) / abs(slope))}
        for n, m in res.items()
    }  # fmt: skip
    for n, r in results["resolution"].items():
        print(f"across={n}: mean x {r['mean_x']:.5f} ± {r['se']:.5f} m, "
              f"{r['deg_from_20']:+.2f}° of φ from 20 across")  # fmt: skip

    keys = jax.random.split(jax.random.PRNGKey(1), 4)
    jit = [ensemble(30.0, jitter_key=k) for k in keys]
    jit_means = [float(m.mean()) for m, _, _ in jit]
    finals = np.stack([p[:, -1].mean(axis=0) for _, p, _ in jit])  # [4, B]
    dx = grid[30.0][2]
    rms = max(float(np.sqrt(np.mean((a - b) ** 2))) for a in finals for b in finals) / dx
    results["jitter"] = {
        "mean_x": jit_means,
        "sd_deg": float(np.std(jit_means, ddof=1) / abs(slope)),
        "largest_profile_rms_spacings": rms,
    }
    print(f"1e-3 jitter of the packings: mean x {np.round(jit_means, 5)}, sd "
          f"{results['jitter']['sd_deg']:.2f}° of φ; mean deposit profiles differ by up to "
          f"{rms:.3f} spacing (RMS)")  # fmt: skip
    (HERE / "sand_packings_results.json").write_text(json.dumps(results, indent=1))

    plot(results)


def plot(results: dict) -> None:
    """docs/validation/sand_packings.png from the results (and the lattice's 1° grid of
    sand_plastic_results.json)."""
    lattice = json.loads((HERE / "sand_plastic_results.json").read_text())
    phis = results["phi"]
    on_grid = "phi_grid" in lattice and len(lattice["phi_grid"]) == len(phis)
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    ax = axes[0]
    if on_grid:
        ax.plot(phis, [r[4] for r in lattice["phi_grid"]], "s--", color="grey",
                label="the square lattice")  # fmt: skip
    for k, r in enumerate(results["loss_each_packing"]):
        ax.plot(phis, r, "-", lw=0.8, alpha=0.6,
                label="one packing, against its own 30° run" if k == 0 else None)  # fmt: skip
    ax.plot(phis, results["loss_of_mean_profiles"], "o-", color="k", lw=2,
            label="the mean of four packings")  # fmt: skip
    ax.set_xlabel("φ [°]")
    ax.set_ylabel("the fit's profile loss against φ = 30°")
    ax.legend(fontsize=7)
    ax = axes[1]
    if on_grid:
        ax.plot(phis, [r[1] for r in lattice["phi_grid"]], "s--", color="grey",
                label="the square lattice")  # fmt: skip
    ax.errorbar(phis, results["mean_x"], yerr=results["mean_x_se"], fmt="o-", color="k",
                capsize=2, label="the mean of four packings")  # fmt: skip
    ax.set_xlabel("φ [°]")
    ax.set_ylabel("mean x of the deposit [m]")
    ax.legend(fontsize=7)
    ax = axes[2]
    res = results["resolution"]
    ns = sorted(res, key=int)
    ax.errorbar([int(n) for n in ns], [res[n]["mean_x"] for n in ns],
                yerr=[res[n]["se"] for n in ns], fmt="o-", color="k", capsize=3,
                label="the mean of four packings, 30°")  # fmt: skip
    m20, half = res["20"]["mean_x"], 0.5 * abs(results["mean_x_per_degree"])
    ax.axhspan(m20 - half, m20 + half, color="tan", alpha=0.4, label="20 across ± 0.5° of φ")
    ax.set_xlabel("particles across the column")
    ax.set_ylabel("mean x of the deposit [m]")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(HERE / "sand_packings.png", dpi=90)


if __name__ == "__main__":
    main()
