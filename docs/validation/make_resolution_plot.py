"""How the elastoplastic collapse converges with the resolution: mean x of the deposit of the
a = 0.5 column of make_plastic_plots.py at φ = 30°, at 20, 30, 40 and 60 particles across, with
the sand's default artificial viscosity α = 0.1, and at 20, 30 and 40 across with the other α of
``ALPHAS``: each case over disordered packings (``fitting.runs.packings``), four from each of the
seeds 0 and 1, and at 20, 30 and 40 across with the α of ``MANY_AT`` (the default, and the α
whose offsets came out smallest over eight) four from each of the seeds 0 to 7, 32 packings, so
that their offsets carry standard errors well below the 0.5° of φ they are held to.

Prints, for each resolution and α, the mean over the packings and its standard error, and its
offset from the finest resolution at α = 0.1 in degrees of φ (mean x falls by
``mean_x_per_degree`` m per degree around 30°, sand_packings_results.json), and two fits of
mean x to the resolution at α = 0.1, growing as ln(across) and converging at first order (as
1/across), each with its χ². Every run's mean x
is kept in sand_resolution_results.json as it is made, so a rerun makes only the runs that are
missing. Draws docs/validation/sand_resolution.png. About 75 minutes on two cores, most of it at 60
across, and about 25 minutes more for the 32 packings of each α of ``MANY_AT``.
Usage: python docs/validation/make_resolution_plot.py [--plot-only]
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
from make_plastic_plots import deposit, sand_x, saved_runs  # noqa: E402

from fitting.observables import mean_distance  # noqa: E402

HERE = Path(__file__).parent
RESULTS = HERE / "sand_resolution_results.json"
ACROSS = (20, 30, 40, 60)
ALPHA = 0.1  # the scene default
ALPHAS = {20: (0.025, 0.05, 0.1, 0.2), 30: (0.025, 0.05, 0.1), 40: (0.025, 0.05, 0.1, 0.2)}
SEEDS = (0, 1)
MANY_AT = (0.05, ALPHA)  # the α with 32 packings at 20, 30 and 40 across
MANY_SEEDS = tuple(range(8))
PACKINGS = 4  # packings per seed
PHI = 30.0


def slope() -> float:
    """d(mean x)/dφ [m per degree] of the four packings at 20 across (make_packing_plots.py)."""
    return json.loads((HERE / "sand_packings_results.json").read_text())["mean_x_per_degree"]


def cases():
    """(across, α) of every set of packings: each resolution at ALPHA, and the ALPHAS series."""
    return [(n, ALPHA) for n in ACROSS] + [
        (n, a) for n, alphas in ALPHAS.items() for a in alphas if a != ALPHA
    ]


def seeds(across: int, alpha: float) -> tuple[int, ...]:
    """The seeds of a case's packings (PACKINGS from each)."""
    return MANY_SEEDS if alpha in MANY_AT and across in ALPHAS else SEEDS


def run_all(runs: list[dict]) -> list[dict]:
    """``runs`` with every packing of every case made, each written to RESULTS as soon as it is
    done."""
    done = {(r["across"], r.get("alpha", ALPHA), r["seed"], r["packing"]) for r in runs}
    for across, alpha in cases():
        for seed in seeds(across, alpha):
            keys = jax.random.split(jax.random.PRNGKey(seed), PACKINGS)
            for n, key in enumerate(keys):
                if (across, alpha, seed, n) in done:
                    continue
                t0 = time.perf_counter()
                s, _, _ = deposit(PHI, across, packing=key, alpha=alpha)
                runs.append({"across": across, "alpha": alpha, "seed": seed, "packing": n,
                             "mean_x": float(mean_distance(sand_x(s))),
                             "seconds": time.perf_counter() - t0})  # fmt: skip
                print(json.dumps(runs[-1]), flush=True)
                RESULTS.write_text(json.dumps({"runs": runs}, indent=1) + "\n")
    return runs


def summary(runs: list[dict], per_degree: float) -> list[dict]:
    """[{across, alpha, mean_x, se, count, deg_from_finest}] over the packings of each case."""
    out = []
    for across, alpha in cases():
        x = np.array([r["mean_x"] for r in runs
                      if r["across"] == across and r.get("alpha", ALPHA) == alpha])  # fmt: skip
        se = float(x.std(ddof=1) / np.sqrt(x.size))
        out.append({"across": across, "alpha": alpha, "mean_x": float(x.mean()), "se": se,
                    "count": int(x.size)})  # fmt: skip
    finest = next(r["mean_x"] for r in out if r["across"] == ACROSS[-1] and r["alpha"] == ALPHA)
    for r in out:
        r["deg_from_finest"] = (r["mean_x"] - finest) / abs(per_degree)
    return out


GROWTHS = {  # the two ways mean x may depend on the resolution n that the fits compare
    "ln": (np.log, "{b:.2f} mm × ln(across) + const"),
    "1/n": (lambda n: 1.0 / np.asarray(n), "{a:.2f} mm − {nb:.1f} mm / across"),
}


def growth_fit(rows: list[dict], growth: str) -> tuple[float, float, float]:
    """(b, a, χ²) of the least-squares line mean x = a + b g(across) through the cases ``rows``,
    each weighted by its standard error, with g of ``GROWTHS``."""
    g = GROWTHS[growth][0]([r["across"] for r in rows])
    x, se = np.array([r["mean_x"] for r in rows]), np.array([r["se"] for r in rows])
    b, a = np.polyfit(g, x, 1, w=1.0 / se)
    return b, a, float(np.sum(((x - a - b * g) / se) ** 2))


def plot(runs: list[dict], table: list[dict], per_degree: float) -> None:
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10.0, 3.8))
    half = 0.5e3 * abs(per_degree)
    finest = next(1e3 * r["mean_x"] for r in table
                  if r["across"] == ACROSS[-1] and r["alpha"] == ALPHA)  # fmt: skip
    for a in (ax, bx):
        a.axhspan(finest - half, finest + half, color="tan", alpha=0.4,
                  label=f"{ACROSS[-1]} across, α = {ALPHA}: ± 0.5° of φ")  # fmt: skip
        a.set_ylabel("mean x of the deposit [mm]")
    for across in ACROSS:
        x = [1e3 * r["mean_x"] for r in runs
             if r["across"] == across and r.get("alpha", ALPHA) == ALPHA]  # fmt: skip
        ax.plot([across] * len(x), x, "o", color="0.6", ms=3)
    rows = [r for r in table if r["alpha"] == ALPHA]
    counts = "/".join(str(r["count"]) for r in rows)
    ax.errorbar([r["across"] for r in rows], [1e3 * r["mean_x"] for r in rows],
                yerr=[1e3 * r["se"] for r in rows], fmt="s-", color="k", capsize=3,
                label=f"mean of {counts} packings ± standard error")  # fmt: skip
    n = np.geomspace(0.9 * ACROSS[0], 1.4 * ACROSS[-1], 50)
    for (growth, (g, label)), style in zip(GROWTHS.items(), ("--", ":"), strict=True):
        b, a, chi2 = growth_fit(rows, growth)
        text = label.format(a=1e3 * a, b=1e3 * b, nb=-1e3 * b) + f" (χ² {chi2:.2f})"
        ax.plot(n, 1e3 * (a + b * g(n)), style, color="C1", lw=1, label=text, zorder=3)
    ax.set_xscale("log")
    ax.set_xticks(ACROSS, [str(n) for n in ACROSS])
    ax.minorticks_off()
    ax.set_xlabel("particles across the column")
    ax.set_title(f"a = 0.5, φ = {PHI:.0f}°, α = {ALPHA}: the packings' runs (grey)")
    ax.legend(fontsize=8, loc="lower right")
    for across, color in zip(ALPHAS, ("C0", "C2", "C3"), strict=True):
        rows = sorted((r for r in table if r["across"] == across), key=lambda r: r["alpha"])
        bx.errorbar([r["alpha"] for r in rows], [1e3 * r["mean_x"] for r in rows],
                    yerr=[1e3 * r["se"] for r in rows], fmt="s-", color=color, capsize=3,
                    label=f"{across} across")  # fmt: skip
    bx.set_xscale("log")
    ticks = sorted({a for alphas in ALPHAS.values() for a in alphas})
    bx.set_xticks(ticks, [f"{a:g}" for a in ticks])
    bx.minorticks_off()
    bx.set_xlabel("the sand's artificial viscosity α")
    bx.set_title("mean of the packings ± standard error")
    bx.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(HERE / "sand_resolution.png", dpi=90)


def main():
    runs = saved_runs(RESULTS, run_all)
    per_degree = slope()
    table = summary(runs, per_degree)
    for r in table:
        print(f"{r['across']} across, α = {r['alpha']}: mean x {r['mean_x']:.5f} ± {r['se']:.5f} "
              f"m over {r['count']} packings, {r['deg_from_finest']:+.2f}° of φ from "
              f"{ACROSS[-1]} across at α = {ALPHA}")  # fmt: skip
    rows = [r for r in table if r["alpha"] == ALPHA]
    b, _, chi2 = growth_fit(rows, "ln")
    print(f"α = {ALPHA}: mean x grows by {1e3 * b:.2f} mm per unit of ln(across), "
          f"{b * np.log(2.0) / abs(per_degree):.2f}° of φ per doubling (χ² {chi2:.2f} over "
          f"{len(rows) - 2} degrees of freedom)")  # fmt: skip
    b, a, chi2 = growth_fit(rows, "1/n")
    print(f"α = {ALPHA}: as a first-order error, mean x = {a:.5f} m {1e3 * b:+.1f} mm / across "
          f"(χ² {chi2:.2f}); {ACROSS[2]} across lies {-b / ACROSS[2] / abs(per_degree):.2f}° of φ "
          "short of that limit")  # fmt: skip
    RESULTS.write_text(json.dumps({"runs": runs, "summary": table}, indent=1) + "\n")
    plot(runs, table, per_degree)


if __name__ == "__main__":
    main()
