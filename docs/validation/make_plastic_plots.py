"""Robustness of the elastoplastic sand law's collapse (SandConfig.model = "elastoplastic"):
deposits over φ, jittered starts and resolutions, and the profile loss over a 1° grid of φ.

Runs the a = 0.5 column of tests/test_sand_plastic_validation.py (L0 = 0.2 m, 1 s) and prints:
  - mean x and toe for φ = 25°..40° every 1° at 20 across, and the profile loss of each deposit
    against the φ = 30° deposit (profiles smoothed over two spacings, fitting.profiles);
  - the spread of mean x over four starts jittered by 1e-3 Δx at φ = 30°;
  - mean x at 20, 30 and 40 across (φ = 30°);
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
from fitting.runs import jittered  # noqa: E402
from jaxsand import load_scene  # noqa: E402
from jaxsand import rollout as ro  # noqa: E402
from jaxsand.core.errors import check  # noqa: E402
from jaxsand.core.state import SAND  # noqa: E402

HERE = Path(__file__).parent
L0, H0 = 0.2, 0.1


def deposit(phi: float, across: int = 20, backend: str = "jax", jitter_key=None):
    dx = L0 / across
    scene = load_scene(
        {
            "domain": {"dim": 2, "lower": [0, 0], "upper": [3 * L0, 1.25 * H0], "spacing": dx},
            "time": {"duration": 1.0, "frame_every": 0.1},
            "sand": {"friction_angle": phi},
            "neighbors": {"backend": backend},
            "body": [{"material": "sand", "shape": "box", "lower": [0, 0], "upper": [L0, H0]}],
        }
    )
    state = scene.state
    if jitter_key is not None:
        state = jittered(state, dx, 1e-3, jitter_key)
    s, nbrs, diag = ro.initialize_jit(state, scene.params, scene.cfg)
    for _ in range(scene.n_frames):
        s, nbrs, diag = ro.advance_jit(s, nbrs, scene.params, scene.cfg, scene.steps_per_frame)
        check(diag, scene.cfg)
    return s, dx


def profile(s, dx):
    bins = jnp.arange(0.0, 3 * L0, 0.005) + 0.0025
    return np.asarray(height_profile(s.x, s.kind, s.mass, SAND, 1600.0, bins, 2 * dx))


def sand_x(s):
    return np.asarray(s.x, np.float64)[np.asarray(s.kind) == SAND]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="every 5°, no resolution study")
    args = ap.parse_args()
    phis = np.arange(25.0, 41.0, 5.0 if args.quick else 1.0)
    results = {}
    runs = {float(p): deposit(float(p)) for p in phis}
    target = profile(*runs[30.0])
    rows = []
    for p, (s, dx) in runs.items():
        loss = float(np.mean(((profile(s, dx) - target) / H0) ** 2))
        rows.append((p, mean_distance(sand_x(s)), runout(sand_x(s), dx), loss))
        print(f"phi={p:4.1f} mean_x={rows[-1][1]:.4f} toe={rows[-1][2]:.4f} loss={loss:.3e}")
    results["phi_grid"] = rows
    slope = np.polyfit([r[0] for r in rows], [r[1] for r in rows], 1)[0]  # m per degree
    keys = jax.random.split(jax.random.PRNGKey(1), 4)
    jit_means = [mean_distance(sand_x(deposit(30.0, jitter_key=k)[0])) for k in keys]
    spread = float(np.std(jit_means))
    print(f"jittered mean_x at 30°: {jit_means}, sd {spread:.2e} m = {spread / abs(slope):.2f}°")
    results["jitter"] = {"mean_x": jit_means, "sd_deg": spread / abs(slope)}
    s_n, dx = deposit(30.0, backend="numba")
    rms = float(np.sqrt(np.mean((profile(s_n, dx) - target) ** 2)))
    print(f"numba vs jax profile RMS {rms:.2e} m = {rms / dx:.3f} spacings")
    results["backends_rms_spacings"] = rms / dx
    if not args.quick:
        res = {}
        for n in (20, 30, 40):
            res[n] = mean_distance(sand_x(deposit(30.0, across=n)[0]))
            print(f"across={n} mean_x={res[n]:.4f} ({(res[n] - res[20]) / abs(slope):+.2f}°)")
        results["resolution_mean_x"] = res
    results["mean_x_per_degree"] = slope
    (HERE / "sand_plastic_results.json").write_text(json.dumps(results, indent=1))

    fig, axes = plt.subplots(2, 2, figsize=(11, 5.5))
    for ax, p in zip(axes[0], (25.0, 35.0), strict=True):
        s, dx = runs[p]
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
    ax.semilogy([r[0] for r in rows], [max(r[3], 1e-12) for r in rows], "o-")
    ax.set_xlabel("φ [°]")
    ax.set_ylabel("profile loss against φ = 30°")
    fig.tight_layout()
    fig.savefig(HERE / "sand_plastic.png", dpi=90)


if __name__ == "__main__":
    main()
