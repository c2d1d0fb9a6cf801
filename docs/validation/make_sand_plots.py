"""Sand validation runs and figures (REFERENCES.md §3–5), finer than tests/test_sand_validation.py.

    python docs/validation/make_sand_plots.py [collapse] [repose] [cut] [rest]

runs the named groups (all when none is named), writes docs/validation/sand_<group>.png and
merges the measured numbers into docs/validation/sand_results.json. The scene builders are the
test file's and its runs measure with the observables of fitting/observables.py, as the tests
do, so the figures show exactly what the tests measure. On two CPU cores: collapse ≈ 15 min,
repose ≈ 8 min, cut ≈ 6 min, rest ≈ 2 min.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1] / "tests"))
import test_sand_validation as tv  # noqa: E402

RESULTS = HERE / "sand_results.json"


def save(group: str, numbers: dict) -> None:
    data = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    data[group] = numbers
    RESULTS.write_text(json.dumps(data, indent=1, sort_keys=True))


def collapse() -> None:
    """Runout and final height against a (Lube 2005 / Lajeunesse 2005), resolution, φ."""
    t0 = time.time()
    numbers = {"band": {}, "runs": []}
    fig, axes = plt.subplots(3, 1, figsize=(9, 9))
    for aspect in (0.5, 1.0):
        numbers["band"][str(aspect)] = [0.85 * 1.2 * aspect, 1.15 * 1.8 * aspect]
        for n in (20, 30, 40):
            rel, height, x = tv.column_collapse(aspect, 30.0, n_across=n, duration=1.2)
            numbers["runs"].append(dict(a=aspect, phi=30.0, n=n, runout=rel, height=height))
            print(f"a={aspect} n={n}: (L-L0)/L0={rel:.3f} H/H0={height:.3f}", flush=True)
            if n == 40:
                ax = axes[0 if aspect == 0.5 else 1]
                ax.scatter(x[:, 0], x[:, 1], s=2, c="tab:brown")
                l0, h0 = tv.COLLAPSE_L0, aspect * tv.COLLAPSE_L0
                ax.plot([0, l0, l0], [h0, h0, 0], "k--", lw=0.8, label="initial column")
                lo, hi = (l0 * (1 + b) for b in numbers["band"][str(aspect)])
                ax.axvspan(lo, hi, color="tab:green", alpha=0.2, label="reference runout band")
                ax.set_aspect("equal")
                ax.set_title(
                    f"a = {aspect}, φ = 30°, 40 particles across: "
                    f"(L∞−L0)/L0 = {rel:.2f}, H∞/H0 = {height:.2f}"
                )
                ax.legend(loc="upper right", fontsize=7)
    for phi in (25.0, 35.0):
        rel, height, _ = tv.column_collapse(0.5, phi, n_across=40, duration=1.2)
        numbers["runs"].append(dict(a=0.5, phi=phi, n=40, runout=rel, height=height))
        print(f"a=0.5 phi={phi} n=40: (L-L0)/L0={rel:.3f} H/H0={height:.3f}", flush=True)
    ax = axes[2]
    for aspect, marker in ((0.5, "o"), (1.0, "s")):
        runs = [r for r in numbers["runs"] if r["a"] == aspect and r["phi"] == 30.0]
        ax.plot(
            [r["n"] for r in runs],
            [r["runout"] for r in runs],
            marker + "-",
            label=f"a = {aspect}, φ = 30°",
        )
        lo, hi = numbers["band"][str(aspect)]
        ax.axhspan(lo, hi, alpha=0.12, color="tab:blue" if aspect == 0.5 else "tab:orange")
    runs = [r for r in numbers["runs"] if r["a"] == 0.5 and r["n"] == 40]
    for r in runs:
        ax.annotate(
            f"φ={r['phi']:.0f}°: {r['runout']:.2f}",
            (40, r["runout"]),
            fontsize=7,
            xytext=(3, 0),
            textcoords="offset points",
        )
    ax.set_xlabel("particles across the column")
    ax.set_ylabel("(L∞ − L0)/L0")
    ax.set_title("runout against resolution (bands: [0.85·1.2a, 1.15·1.8a])")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(HERE / "sand_collapse.png", dpi=110)
    numbers["wall_s"] = time.time() - t0
    save("collapse", numbers)


def repose() -> None:
    """Poured heaps: β on the middle 60 % of the flanks against φ; cohesion."""
    t0 = time.time()
    numbers = {"runs": []}
    cases = [(25.0, 0.0), (30.0, 0.0), (35.0, 0.0), (30.0, tv.COHESION_HEAP)]
    fig, axes = plt.subplots(len(cases) + 1, 1, figsize=(9, 11))
    for ax, (phi, coh) in zip(axes, cases, strict=False):
        (left, right), x = tv.poured_heap(phi, cohesion=coh)
        beta = 0.5 * (left + right)
        numbers["runs"].append(dict(phi=phi, cohesion=coh, left=left, right=right, beta=beta))
        print(f"phi={phi} c={coh}: beta = {left:.1f} / {right:.1f} (mean {beta:.1f})", flush=True)
        ax.scatter(x[:, 0], x[:, 1], s=2, c="tab:brown")
        top = x[:, 1].max()
        for side in (-1, 1):
            xs = np.linspace(0, top / math.tan(math.radians(phi)), 2)
            ax.plot(0.3 + side * xs, top - xs * math.tan(math.radians(phi)), "g--", lw=0.8)
        ax.set_aspect("equal")
        ax.set_ylim(0, top * 1.2)
        ax.set_title(
            f"φ = {phi:.0f}°, c = {coh:.0f} Pa: β = {left:.1f}° / {right:.1f}° (dashed: slope φ)",
            fontsize=9,
        )
    ax = axes[-1]
    dry = [r for r in numbers["runs"] if r["cohesion"] == 0.0]
    phis = np.array([r["phi"] for r in dry])
    ax.fill_between(phis, phis - 3, phis + 3, alpha=0.2, color="tab:green", label="φ ± 3°")
    ax.plot(phis, [r["beta"] for r in dry], "o-", label="β (mean of the two flanks)")
    ax.plot(phis, [r["left"] for r in dry], "v", ms=4, label="left flank")
    ax.plot(phis, [r["right"] for r in dry], "^", ms=4, label="right flank")
    coh = [r for r in numbers["runs"] if r["cohesion"] > 0]
    ax.plot(
        [r["phi"] for r in coh],
        [r["beta"] for r in coh],
        "r*",
        ms=10,
        label=f"c = {tv.COHESION_HEAP:.0f} Pa",
    )
    stop = np.degrees(np.arctan(np.sqrt(1.5) * np.sin(np.radians(phis))))
    ax.plot(phis, stop, "k:", label="infinite-slope stop angle of eq. (8)")
    ax.set_xlabel("φ [°]")
    ax.set_ylabel("β [°]")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(HERE / "sand_repose.png", dpi=110)
    numbers["wall_s"] = time.time() - t0
    save("repose", numbers)


def cut() -> None:
    """Vertical cuts of 0.6, 1.0, 1.6 H_c for two (c, φ) pairs."""
    t0 = time.time()
    numbers = {"runs": []}
    fracs = (0.6, 1.0, 1.6)
    fig, axes = plt.subplots(2, len(fracs), figsize=(12, 6))
    for row, phi in enumerate((30.0, 15.0)):
        c = tv.critical_height_cohesion(phi, tv.CUT_HC_LAYERS * tv.CUT_SPACING)
        for col, frac in enumerate(fracs):
            face, anyp, drop, x0, x = tv.vertical_cut(phi, frac, 1.0)
            numbers["runs"].append(
                dict(phi=phi, cohesion=c, fraction=frac, face=face, any=anyp, drop=drop)
            )
            print(
                f"phi={phi} c={c:.0f} {frac} Hc: face {face:.2f} dx, top drop {drop:.2f} dx",
                flush=True,
            )
            ax = axes[row, col]
            ax.scatter(x0[:, 0], x0[:, 1], s=1, c="0.8")
            ax.scatter(x[:, 0], x[:, 1], s=1, c="tab:brown")
            ax.set_aspect("equal")
            ax.set_title(
                f"φ={phi:.0f}°, c={c:.0f} Pa, {frac} H_c after 1 s:\nface moved {face:.2f} Δx",
                fontsize=8,
            )
    fig.suptitle("vertical cut (grey: initial, brown: after 1 s); H_c = (4c/γ) tan(45°+φ/2)")
    fig.tight_layout()
    fig.savefig(HERE / "sand_cut.png", dpi=110)
    numbers["wall_s"] = time.time() - t0
    save("cut", numbers)


def rest() -> None:
    """A bed at rest: largest displacement against time."""
    t0 = time.time()
    dx = 0.005
    width, depth = 40 * dx, 10 * dx
    scene = tv.sand_scene((width, 2.0 * depth), dx, [((0.0, 0.0), (width, depth))])
    state, nbrs, params = tv.start(scene)
    x_init = tv.sand_positions(state)
    ts, disp, rigid = [], [], []

    def record(t, s, d):
        ts.append(t)
        disp.append(np.linalg.norm(tv.sand_positions(s) - x_init, axis=1).max() / dx)
        rigid.append(int(d["sand"].n_rigid))

    tv.advance(state, nbrs, params, scene.cfg, 2.2, chunk=0.02, callback=record)
    ts, disp = np.array(ts), np.array(disp)
    settled = disp[np.searchsorted(ts, 0.2 - 1e-9)]
    after = np.abs(disp[ts >= 0.2] - settled).max()
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(ts, disp, label="max |x(t) − x(0)| / Δx")
    ax.axhline(settled + 0.1, color="r", ls="--", lw=0.8, label="settled + 0.1 Δx")
    ax.set_xlabel("t [s]")
    ax.legend(fontsize=8)
    ax.set_title(
        f"bed 40 × 10 at rest: settles by {settled:.3f} Δx, then moves ≤ {after:.4f} Δx in 2 s"
    )
    fig.tight_layout()
    fig.savefig(HERE / "sand_rest.png", dpi=110)
    save(
        "rest",
        dict(
            settle=float(settled),
            after=float(after),
            n_rigid_last=rigid[-1],
            n=len(x_init),
            wall_s=time.time() - t0,
        ),
    )
    print(f"bed: settle {settled:.3f} dx, then {after:.4f} dx", flush=True)


GROUPS = {"collapse": collapse, "repose": repose, "cut": cut, "rest": rest}

if __name__ == "__main__":
    for name in sys.argv[1:] or list(GROUPS):
        GROUPS[name]()
