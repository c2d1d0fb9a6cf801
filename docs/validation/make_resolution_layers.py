"""Where in the column the resolution's offset of mean x comes from: the a = 0.5 collapse of
make_plastic_plots.py at φ = 30°, at 20 and 40 particles across with the default α = 0.1 over
the 32 disordered packings of make_resolution_plot.py (four from each of the seeds 0 to 7), and
at equal α h (40 across at α = 0.2, 20 across at α = 0.05) over eight (seeds 0 and 1). Each
particle is put in one of ``LAYERS`` layers by its height at the start; the deposit's mean x is
the start's (L0/2 at either resolution) plus the sum over the layers of each layer's share of the
particles times its mean horizontal displacement, so a difference of mean x between two cases
splits into the layers' shares.

Prints, for each comparison of ``COMPARISONS``, the difference of mean x and of median x, and for
each layer its mean displacement in both cases and its share of the difference (± the standard
error of the differences between the runs of the same packing key). Every run is kept in
sand_resolution_layers_results.json as it is made, so a rerun makes only the runs that are
missing. Draws docs/validation/sand_resolution_layers.png. About 40 minutes on two cores.
Usage: python docs/validation/make_resolution_layers.py [--plot-only]
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import jax
import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from make_plastic_plots import H0, deposit, sand_x, saved_runs, start  # noqa: E402

HERE = Path(__file__).parent
RESULTS = HERE / "sand_resolution_layers_results.json"
ALPHA = 0.1  # the scene default
CASES = {  # (across, α): the seeds of its packings
    (20, ALPHA): tuple(range(8)),
    (40, ALPHA): tuple(range(8)),
    (20, ALPHA / 2): (0, 1),
    (40, 2 * ALPHA): (0, 1),
}
COMPARISONS = (  # (coarser case, finer case)
    ((20, ALPHA), (40, ALPHA)),
    ((20, ALPHA), (40, 2 * ALPHA)),
    ((20, ALPHA / 2), (40, ALPHA)),
)
PACKINGS = 4  # packings per seed, as in make_resolution_plot.py
LAYERS = 10
TOP, MIDDLE = slice(7, 10), slice(3, 6)  # the layers of z0/H0 in [0.7, 1) and [0.3, 0.6)
PHI = 30.0


def layer_shares(x0: np.ndarray, x1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(share of the particles [LAYERS], mean horizontal displacement [LAYERS] [m]) of the layers
    of start height z0/H0 in [k, k + 1)/LAYERS, from the sand's positions at the start x0 [N, 2]
    and at the end x1 [N, 2]."""
    layer = np.clip((x0[:, 1] / H0 * LAYERS).astype(int), 0, LAYERS - 1)
    count = np.bincount(layer, minlength=LAYERS)
    moved = np.bincount(layer, x1[:, 0] - x0[:, 0], minlength=LAYERS)
    return count / x0.shape[0], moved / np.maximum(count, 1)


def run_all(runs: list[dict]) -> list[dict]:
    """``runs`` with every packing of every case made, each written to RESULTS as soon as it is
    done."""
    done = {(r["across"], r["alpha"], r["seed"], r["packing"]) for r in runs}
    for (across, alpha), seeds in CASES.items():
        for seed in seeds:
            keys = jax.random.split(jax.random.PRNGKey(seed), PACKINGS)
            for n, key in enumerate(keys):
                if (across, alpha, seed, n) in done:
                    continue
                t0 = time.perf_counter()
                x0 = sand_x(start(PHI, across, packing=key, alpha=alpha)[1])
                x1 = sand_x(deposit(PHI, across, packing=key, alpha=alpha)[0])
                share, moved = layer_shares(x0, x1)
                runs.append({"across": across, "alpha": alpha, "seed": seed, "packing": n,
                             "start_x": float(x0[:, 0].mean()),
                             "mean_x": float(x1[:, 0].mean()),
                             "median_x": float(np.median(x1[:, 0])),
                             "share": share.tolist(), "moved": moved.tolist(),
                             "seconds": time.perf_counter() - t0})  # fmt: skip
                print(json.dumps({k: runs[-1][k] for k in ("across", "alpha", "seed", "packing",
                                  "mean_x", "seconds")}), flush=True)  # fmt: skip
                RESULTS.write_text(json.dumps({"runs": runs}, indent=1) + "\n")
    return runs


def case_runs(runs: list[dict], case: tuple[int, float], seeds) -> dict:
    """The case's runs of the packings of ``seeds``, keyed by (seed, packing)."""
    across, alpha = case
    return {(r["seed"], r["packing"]): r for r in runs
            if r["across"] == across and r["alpha"] == alpha and r["seed"] in seeds}  # fmt: skip


def measures(rs: list[dict]) -> dict[str, np.ndarray]:
    """Per run [R, ...]: start, mean and median x, the layers' displacements and their shares
    of the displacement of the mean, and those shares summed over the TOP and MIDDLE layers."""
    share, moved = np.array([r["share"] for r in rs]), np.array([r["moved"] for r in rs])
    contribution = share * moved
    return {name: np.array([r[name] for r in rs]) for name in ("start_x", "mean_x", "median_x")} | {
        "moved": moved, "contribution": contribution,
        "top": contribution[:, TOP].sum(1), "middle": contribution[:, MIDDLE].sum(1),
    }  # fmt: skip


def compare(runs: list[dict], coarse: tuple[int, float], fine: tuple[int, float]) -> dict:
    """Means over the packings of both cases' measures and of their differences (fine − coarse)
    with standard errors, the differences taken between the runs of the same packing key."""
    seeds = set(CASES[coarse]) & set(CASES[fine])
    a, b = case_runs(runs, coarse, seeds), case_runs(runs, fine, seeds)
    keys = sorted(a.keys() & b.keys())
    ma, mb = measures([a[k] for k in keys]), measures([b[k] for k in keys])
    out = {"coarse": list(coarse), "fine": list(fine), "count": len(keys)}
    for name in ma:
        d = mb[name] - ma[name]
        out[name] = [ma[name].mean(0).tolist(), mb[name].mean(0).tolist()]
        out[name + "_difference"] = d.mean(0).tolist()
        out[name + "_se"] = (d.std(0, ddof=1) / np.sqrt(len(keys))).tolist()
    return out


def label(case: tuple[int, float]) -> str:
    return f"{case[0]} across, α = {case[1]:g}"


def plot(table: list[dict]) -> None:
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10.5, 4.0))
    z = (np.arange(LAYERS) + 0.5) / LAYERS
    first, equal = table[0], table[1]
    for moved, case, color, style in ((first["moved"][0], first["coarse"], "C0", "o-"),
                                      (first["moved"][1], first["fine"], "C3", "o-"),
                                      (equal["moved"][1], equal["fine"], "C3", "s--")):  # fmt: skip
        ax.plot(1e3 * np.array(moved), z, style, color=color, ms=4, label=label(case))
    ax.set_xlabel("mean horizontal displacement of the layer [mm]")
    ax.set_ylabel("the layer's height at the start / H0")
    ax.set_title(f"a = 0.5, φ = {PHI:.0f}°: how far each layer moved")
    ax.legend(fontsize=8)
    width = 0.4 / LAYERS
    for row, shift, color in ((first, width / 2, "0.5"), (equal, -width / 2, "C2")):
        bx.barh(z + shift, 1e3 * np.array(row["contribution_difference"]), height=width,
                xerr=1e3 * np.array(row["contribution_se"]), color=color, capsize=2,
                label=f"{label(tuple(row['fine']))} − {label(tuple(row['coarse']))} "
                      f"({row['count']} packings): {1e3 * row['mean_x_difference']:+.2f} ± "
                      f"{1e3 * row['mean_x_se']:.2f} mm")  # fmt: skip
    bx.axvline(0.0, color="k", lw=0.8)
    bx.set_xlabel("the layer's share of the difference of mean x [mm]")
    bx.set_title("the difference of mean x, layer by layer (± standard error)", fontsize=10)
    bx.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(HERE / "sand_resolution_layers.png", dpi=90)


def main():
    runs = saved_runs(RESULTS, run_all)
    table = [compare(runs, coarse, fine) for coarse, fine in COMPARISONS]
    for row in table:
        mm = {k: 1e3 * np.asarray(row[k]) for k in row if k not in ("coarse", "fine", "count")}
        print(f"\n{label(tuple(row['fine']))} − {label(tuple(row['coarse']))}, {row['count']} "
              f"packings: mean x {mm['mean_x_difference']:+.3f} ± {mm['mean_x_se']:.3f} mm "
              f"(the start's {mm['start_x_difference']:+.3f}), median x "
              f"{mm['median_x_difference']:+.3f} ± {mm['median_x_se']:.3f} mm; the layers of "
              f"z0/H0 in [0.7, 1) {mm['top_difference']:+.3f} ± {mm['top_se']:.3f} mm, in "
              f"[0.3, 0.6) {mm['middle_difference']:+.3f} ± {mm['middle_se']:.3f} mm")  # fmt: skip
        print("layer (z0/H0)   moved [mm]        difference [mm]   share of mean x's [mm]")
        for k in range(LAYERS):
            print(f"{k / LAYERS:.1f}–{(k + 1) / LAYERS:.1f}   {mm['moved'][0][k]:7.2f} "
                  f"{mm['moved'][1][k]:7.2f}   {mm['moved_difference'][k]:+6.2f} ± "
                  f"{mm['moved_se'][k]:.2f}    {mm['contribution_difference'][k]:+.3f} ± "
                  f"{mm['contribution_se'][k]:.3f}")  # fmt: skip
    RESULTS.write_text(json.dumps({"runs": runs, "comparisons": table}, indent=1) + "\n")
    plot(table)


if __name__ == "__main__":
    main()
