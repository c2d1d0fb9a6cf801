"""What else the elastoplastic collapse's deposit depends on, besides φ, the resolution and the
artificial viscosity (make_resolution_plot.py): the time step, the elastic stiffness, the
kernel's support radius in spacings and the floor's friction, and why the support matters.

1. Mean x of the deposit of the a = 0.5 column of make_plastic_plots.py at φ = 30°, 20 across,
   over 16 disordered packings (``fitting.runs.packings``, seed 2), with the scene's defaults and
   with one thing changed at a time (``cases``): Δt halved; E four times (the elastic wave speed
   c doubled) with α halved, so that the artificial viscosity's α c h is kept; the support h at
   2.5, 3.5 and 4 spacings instead of 3; the floor's Coulomb friction on the whole load
   ([sand] wall_friction = "load") instead of on the first layer ("contact"), alone, with a
   support of 4 spacings and with α halved. Each case runs the same 16 packings, so its offset
   from the defaults is the mean of 16 paired differences (± their standard error), in mm and in
   degrees of φ (``mean_x_per_degree``, sand_packings_results.json).
2. With the friction on the whole load: d(mean x)/dφ from φ = 29° and 31° (16 packings), and
   mean x at 30 and 40 across (the first 8 of the packings).
3. Why the support matters: the columns at rest (the stress at rest, no step taken) on the
   lattice and on four packings, at 20 and 40 across and at each support, with
     - the RMS over the particles of the column's middle (0.25–0.75 L0 across, 0.3–0.7 H0 up) of
       the net acceleration, gravity plus the momentum balance's (``stress_acceleration``), in
       units of g: zero for a column in equilibrium. The symmetric SPH divergence
       Σ m_j (σ_i/ρ_i² + σ_j/ρ_j²) ∇W_ij carries, on disordered particles, the zeroth-order
       error 2 σ_i/ρ_i² Σ m_j ∇W_ij, which does not vanish as the particles get finer at a fixed
       support in spacings: σ is set by the column's weight, and the error grows as 1/h;
     - the share of the walls' push on the floor that the first layer (within
       ``boundary.friction.WALL_CONTACT`` spacings of the floor) carries: under "contact" the
       floor's Coulomb friction acts on that layer alone, so the floor's friction is that share
       of tan φ times the load.

Every run is kept in sand_support_results.json as it is made (a rerun makes the missing ones).
Draws docs/validation/sand_support.png. About 35 minutes on one core.
Usage: python docs/validation/make_support_study.py [--plot-only]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from make_plastic_plots import H0, L0, column, deposit, sand_x  # noqa: E402

from fitting.observables import mean_distance  # noqa: E402
from fitting.runs import PACKING, jittered  # noqa: E402
from jaxsand import rollout as ro  # noqa: E402
from jaxsand.backends import resolve  # noqa: E402
from jaxsand.boundary.friction import WALL_CONTACT  # noqa: E402
from jaxsand.boundary.images import find_images  # noqa: E402
from jaxsand.core.state import SAND  # noqa: E402
from jaxsand.physics.sand.elastoplastic import stress_acceleration  # noqa: E402

HERE = Path(__file__).parent
RESULTS = HERE / "sand_support_results.json"
PHI, ACROSS, SEED, PACKINGS = 30.0, 20, 2, 16
SUPPORTS = (2.5, 3.0, 3.5, 4.0)
RESOLUTIONS = (30, 40)  # the series with the floor's friction on the whole load
GRAVITY = 9.81


def cases() -> dict[str, tuple[int, float, dict]]:
    """name -> (particles across, φ [°], the scene overrides of ``make_plastic_plots.column``)
    of each case; all but the resolution series at 20 across and φ = 30°."""
    base = column(PHI, ACROSS)
    dt, e = base.cfg.dt, float(base.params.sand.youngs_modulus)
    alpha = float(base.params.sand.artificial_viscosity)
    load = {"sand": {"wall_friction": "load"}}
    out = {
        "defaults": (ACROSS, PHI, {}),
        "Δt / 2": (ACROSS, PHI, {"time": {"dt": dt / 2}}),
        "E × 4, α / 2": (
            ACROSS, PHI, {"sand": {"youngs_modulus": 4 * e, "artificial_viscosity": alpha / 2}}
        ),
        **{f"support {s:g} Δx": (ACROSS, PHI, {"domain": {"support": s}})
           for s in SUPPORTS if s != 3.0},
        "friction on the load": (ACROSS, PHI, load),
        "friction on the load, support 4 Δx": (ACROSS, PHI, load | {"domain": {"support": 4.0}}),
        "friction on the load, α / 2": (
            ACROSS, PHI, {"sand": {"wall_friction": "load", "artificial_viscosity": alpha / 2}}
        ),
    }  # fmt: skip
    for phi in (PHI - 1.0, PHI + 1.0):
        out[f"friction on the load, φ = {phi:g}°"] = (ACROSS, phi, load)
    for across in RESOLUTIONS:
        out[f"friction on the load, {across} across"] = (across, PHI, load)
    return out


def run_all(runs: list[dict]) -> list[dict]:
    """``runs`` with every packing of every case made (PACKINGS at 20 across, half as many at
    the finer resolutions), each written to RESULTS when done."""
    done = {(r["case"], r["packing"]) for r in runs}
    keys = jax.random.split(jax.random.PRNGKey(SEED), PACKINGS)
    for name, (across, phi, overrides) in cases().items():
        for n, key in enumerate(keys[: PACKINGS if across == ACROSS else PACKINGS // 2]):
            if (name, n) in done:
                continue
            t0 = time.perf_counter()
            s, _, _ = deposit(phi, across, packing=key, overrides=overrides)
            runs.append({"case": name, "packing": n, "mean_x": float(mean_distance(sand_x(s))),
                         "seconds": time.perf_counter() - t0})  # fmt: skip
            print(json.dumps(runs[-1]), flush=True)
            write(runs, None)
    return runs


def by_case(runs: list[dict]) -> dict[str, dict[int, float]]:
    out = {}
    for r in runs:
        out.setdefault(r["case"], {})[r["packing"]] = r["mean_x"]
    return out


def paired(a: dict[int, float], b: dict[int, float]) -> tuple[float, float]:
    """The mean [mm] of a − b over their common packings, and its standard error."""
    d = np.array([a[k] - b[k] for k in sorted(set(a) & set(b))]) * 1e3
    return float(d.mean()), float(d.std(ddof=1) / np.sqrt(d.size))


def offsets(runs: list[dict], per_degree: float) -> list[dict]:
    """[{case, mean_x, offset_mm, se_mm, offset_deg, se_deg}]: each case at 20 across and its
    paired offset from the defaults over the packings, in degrees of φ at ``per_degree`` [m per
    degree]."""
    by = by_case(runs)
    out = []
    for name, (across, phi, _) in cases().items():
        if across != ACROSS or phi != PHI:
            continue
        mean, se = paired(by[name], by["defaults"])
        mm = 1e3 * abs(per_degree)
        out.append({"case": name, "mean_x": float(np.mean(list(by[name].values()))),
                    "offset_mm": mean, "se_mm": se,
                    "offset_deg": mean / mm, "se_deg": se / mm})  # fmt: skip
    return out


def load_series(runs: list[dict]) -> dict:
    """With the floor's friction on the whole load: d(mean x)/dφ [m per degree] from the paired
    runs at φ ± 1°, and mean x at 20, 30 and 40 across (± the standard error over the packings)
    with its offset from 20 across in degrees of φ at that slope."""
    by = by_case(runs)
    slope = paired(by[f"friction on the load, φ = {PHI + 1:g}°"],
                   by[f"friction on the load, φ = {PHI - 1:g}°"])  # fmt: skip
    per_degree = -abs(slope[0]) / 2e3
    rows = []
    coarse = np.array(list(by["friction on the load"].values()))
    for across in (ACROSS, *RESOLUTIONS):
        x = coarse if across == ACROSS else np.array(
            list(by[f"friction on the load, {across} across"].values()))  # fmt: skip
        se = float(x.std(ddof=1) / np.sqrt(x.size))
        diff = float(x.mean() - coarse.mean())
        rows.append({"across": across, "mean_x": float(x.mean()), "se": se, "count": int(x.size),
                     "deg_from_20": diff / abs(per_degree)})  # fmt: skip
    return {"per_degree": per_degree, "slope_mm_per_2deg": slope, "resolutions": rows}


def at_rest(across: int, support: float, packing) -> dict:
    """The column at rest (``ro.initialize``: the stress at rest) on the lattice (packing None)
    or a packing: the RMS net acceleration of its middle in g, and the first layer's share of
    the walls' push on the floor's middle."""
    scene = column(PHI, across, overrides={"domain": {"support": support}})
    dx, state = L0 / across, scene.state
    if packing is not None:
        state = jittered(state, dx, PACKING, packing)
    cfg = resolve(scene.cfg)
    s, nbrs, _ = ro.initialize_jit(state, scene.params, scene.cfg)
    images = find_images(s.x, s.alive, s.h, cfg)
    terms = stress_acceleration(s, nbrs.nbr, images, s.stress, scene.params, cfg)
    sand = np.asarray(s.kind == SAND)
    x, y = np.asarray(s.x[:, 0]), np.asarray(s.x[:, 1])
    net = np.asarray(terms.neighbors + terms.walls) - np.array([0.0, GRAVITY])
    core = sand & (x > 0.25 * L0) & (x < 0.75 * L0) & (y > 0.3 * H0) & (y < 0.7 * H0)
    floor = sand & (x > 0.25 * L0) & (x < 0.75 * L0)
    push = np.asarray(s.mass) * np.asarray(terms.walls[:, 1])
    first = floor & (y < WALL_CONTACT * dx)
    return {"rms_g": float(np.sqrt(np.mean(np.sum(net[core] ** 2, axis=1))) / GRAVITY),
            "first_layer_share": float(push[first].sum() / push[floor].sum())}  # fmt: skip


def imbalance() -> list[dict]:
    """``at_rest`` for 20 and 40 across at every support: the lattice, and the mean of four
    packings (seed 0)."""
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    out = []
    for support in SUPPORTS:
        for across in (20, 40):
            lattice = at_rest(across, support, None)
            packed = [at_rest(across, support, k) for k in keys]
            out.append({"support": support, "across": across,
                        "lattice_rms_g": lattice["rms_g"],
                        "packing_rms_g": float(np.mean([p["rms_g"] for p in packed])),
                        "lattice_first_layer_share": lattice["first_layer_share"],
                        "packing_first_layer_share":
                            float(np.mean([p["first_layer_share"] for p in packed]))})  # fmt: skip
    return out


def write(runs, table, rest=None, series=None) -> None:
    out = {"runs": runs, "offsets": table, "at_rest": rest, "friction_on_the_load": series}
    RESULTS.write_text(json.dumps(out, indent=1) + "\n")


def plot(table: list[dict], rest: list[dict]) -> None:
    fig, (ax, bx, cx) = plt.subplots(1, 3, figsize=(14.0, 3.8), width_ratios=(1.4, 1, 1))
    rows = table[1:]
    ax.barh([r["case"] for r in rows], [r["offset_deg"] for r in rows],
            xerr=[r["se_deg"] for r in rows], color="tan", capsize=3)  # fmt: skip
    ax.axvspan(-0.5, 0.5, color="0.85", label="± 0.5° of φ")
    ax.axvline(0.0, color="k", lw=0.8)
    ax.invert_yaxis()
    ax.set_xlabel("offset of mean x from the defaults [degrees of φ]")
    ax.set_title(f"20 across, φ = {PHI:.0f}°, {PACKINGS} packings, paired", fontsize=10)
    ax.legend(fontsize=8)
    for across, marker in ((20, "o"), (40, "s")):
        r = [q for q in rest if q["across"] == across]
        h = [q["support"] for q in r]
        label = f"packings, {across} across"
        bx.plot(h, [q["packing_rms_g"] for q in r], marker + "-", label=label)
        bx.plot(h, [q["lattice_rms_g"] for q in r], marker + ":", color="0.5",
                label=f"lattice, {across} across")  # fmt: skip
        cx.plot(h, [q["packing_first_layer_share"] for q in r], marker + "-", label=label)
        cx.plot(h, [q["lattice_first_layer_share"] for q in r], marker + ":", color="0.5",
                label=f"lattice, {across} across")  # fmt: skip
    bx.set_xlabel("support h [spacings]")
    bx.set_ylabel("RMS net acceleration [g]")
    bx.set_title("at rest: the zeroth-order error", fontsize=10)
    bx.legend(fontsize=8)
    cx.set_xlabel("support h [spacings]")
    cx.set_ylabel("share of the floor's push")
    cx.set_title("at rest: the first layer's share", fontsize=10)
    cx.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(HERE / "sand_support.png", dpi=90)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--plot-only", action="store_true", help="redraw from the results file")
    args = ap.parse_args()
    saved = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    runs = saved.get("runs", [])
    rest = saved.get("at_rest")
    if not args.plot_only:
        runs = run_all(runs)
        rest = imbalance()
    per_degree = json.loads((HERE / "sand_packings_results.json").read_text())["mean_x_per_degree"]
    table = offsets(runs, per_degree)
    series = load_series(runs)
    for r in table:
        print(f"{r['case']}: mean x {r['mean_x']:.5f} m, {r['offset_mm']:+.2f} ± "
              f"{r['se_mm']:.2f} mm = {r['offset_deg']:+.2f} ± {r['se_deg']:.2f}° of φ from the "
              "defaults")  # fmt: skip
    for q in rest:
        print(f"support {q['support']:g} Δx, {q['across']} across: net acceleration at rest "
              f"{q['lattice_rms_g']:.3f} g (lattice), {q['packing_rms_g']:.3f} g (packings); "
              f"first layer's share of the floor's push {q['lattice_first_layer_share']:.3f} "
              f"(lattice), {q['packing_first_layer_share']:.3f} (packings)")  # fmt: skip
    print(f"friction on the load: d(mean x)/dφ = {1e3 * series['per_degree']:.3f} mm per degree")
    for r in series["resolutions"]:
        print(f"friction on the load, {r['across']} across: mean x {r['mean_x']:.5f} ± "
              f"{r['se']:.5f} m over {r['count']} packings, {r['deg_from_20']:+.2f}° of φ from "
              f"{ACROSS} across")  # fmt: skip
    write(runs, table, rest, series)
    plot(table, rest)


if __name__ == "__main__":
    main()
