"""The thesis's scene in 2D (acceptance e, 2D part): a column of water falls on a damp sand castle.

Box 0.6 × 0.3 m, spacing 0.01 m; a water column 0.1 × 0.2 m at the left wall; a castle 0.12 m
wide and 0.12 m tall (saturation 0.05, c_cap = 600 Pa, φ = 30°, κ = 1e-9 m²) at x = 0.3–0.42 m.
Runs 0.6 s on the JAX backend and draws docs/validation/thesis_scene_2d.png: four frames coloured
by material and saturation, and the absorbed share of the water (absorbed / (free + absorbed))
over time; prints the checks (no NaN, no particle outside the box, water conserved).
Usage: python docs/validation/thesis_scene_2d.py
"""

from __future__ import annotations

from pathlib import Path

import jax
import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from jaxsand import load_scene  # noqa: E402
from jaxsand import rollout as ro  # noqa: E402
from jaxsand.core.errors import check  # noqa: E402
from jaxsand.core.state import SAND, WATER  # noqa: E402

HERE = Path(__file__).parent
SCENE = {
    "name": "thesis_scene_2d",
    "domain": {"dim": 2, "lower": [0.0, 0.0], "upper": [0.6, 0.3], "spacing": 0.01},
    "time": {"duration": 0.6, "frame_every": 0.02},
    "sand": {
        "porosity": 0.4,
        "permeability": 1e-9,
        "capillary_cohesion": 600.0,
        "friction_angle": 30.0,
    },  # fmt: skip
    "neighbors": {"backend": "jax", "wall_capacity": 600},
    "body": [
        {"material": "water", "shape": "box", "lower": [0.0, 0.0], "upper": [0.1, 0.2]},
        {
            "material": "sand",
            "shape": "box",
            "lower": [0.3, 0.0],
            "upper": [0.42, 0.12],
            "saturation": 0.05,
        },  # fmt: skip
    ],
}


def main() -> None:
    sc = load_scene(SCENE)
    state, nbrs, _ = ro.initialize_jit(sc.state, sc.params, sc.cfg)
    steps = sc.steps_per_frame * sc.n_frames
    final, _, frames, diag = ro.rollout_jit(
        state, nbrs, sc.params, sc.cfg, steps, sc.steps_per_frame
    )
    check(diag, sc.cfg)
    fr = jax.tree.map(np.asarray, frames)
    t = (np.arange(fr.kind.shape[0]) + 1) * sc.frame_every
    free = np.sum(np.where(fr.kind == WATER, fr.mass, 0.0), axis=1)
    held = np.sum(fr.absorbed, axis=1)
    total0 = float(np.sum(np.where(np.asarray(state.kind) == WATER, state.mass, 0.0)))
    total0 += float(np.sum(state.absorbed))
    alive = fr.kind > 0
    lo, hi = np.array(sc.cfg.lower), np.array(sc.cfg.upper)
    inside = np.all((fr.x >= lo - 1e-6) & (fr.x <= hi + 1e-6), axis=-1) | ~alive
    print(f"steps {steps}, dt {sc.cfg.dt:.3g} s; NaN: {bool(np.isnan(fr.x[alive]).any())}; "
          f"outside the box: {int(np.sum(~inside))}; water conserved to "
          f"{abs(free[-1] + held[-1] - total0) / total0:.2g}; absorbed share at the end "
          f"{held[-1] / (free[-1] + held[-1]):.3f}; released {int(np.sum(diag['porous'].released))}"
          f", emitted {int(np.sum(diag['porous'].emitted))}")  # fmt: skip
    fig = plt.figure(figsize=(12, 5.5), layout="constrained")
    frame_axes = []
    for n, k in enumerate(np.linspace(0, len(t) - 1, 4).astype(int)):
        ax = fig.add_subplot(2, 3, (1, 2, 4, 5)[n])
        frame_axes.append(ax)
        w, s = fr.kind[k] == WATER, fr.kind[k] == SAND
        ax.scatter(*fr.x[k][w].T, s=4, c="tab:blue")
        pts = ax.scatter(*fr.x[k][s].T, s=4, c=fr.saturation[k][s], cmap="YlOrBr_r", vmin=0,
                         vmax=1)  # fmt: skip
        ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), aspect="equal", title=f"t = {t[k]:.2f} s")
    fig.colorbar(pts, ax=frame_axes, label="sand saturation", shrink=0.5, location="bottom")
    ax = fig.add_subplot(1, 3, 3)
    ax.plot(t, held / (free + held))
    ax.set(xlabel="t [s]", title="water the castle holds: absorbed / all")
    fig.savefig(HERE / "thesis_scene_2d.png", dpi=110)


if __name__ == "__main__":
    main()
