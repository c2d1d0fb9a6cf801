"""The thesis's scene (acceptance e of the porous issue): a column of water falls on a damp sand
castle, in 2D or 3D.

2D: box 0.6 × 0.3 m, a water column 0.1 × 0.2 m at the left wall, a castle 0.12 m wide and tall
at x = 0.3–0.42 m. 3D: the same in a box 0.3 m deep, the column 0.1 m deep in the corner, the
castle a block 0.12 m on a side in the middle of the depth. Spacing 0.01 m; the castle damp
(saturation 0.05, c_cap = 600 Pa, φ = 30°, κ = 1e-9 m²). Runs 0.6 s with ``jaxsand.driver``
(frames to ``--out``), then prints the checks (no NaN, no particle outside the box, water
conserved) and draws docs/validation/thesis_scene_{2d,3d}.png: four frames coloured by material
and saturation (the run's preview; in 3D side projections and perspective views) beside the
absorbed share of the water, absorbed / (free + absorbed), over time.

    python docs/validation/thesis_scene.py --dim 2
    python docs/validation/thesis_scene.py --dim 3 --out out/thesis_3d
"""

from __future__ import annotations

import argparse
import io
import tempfile
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from jaxsand import driver, load_scene  # noqa: E402
from jaxsand.core.state import SAND, WATER  # noqa: E402
from jaxsand.io import load_frames  # noqa: E402
from jaxsand.render import View, preview_figure  # noqa: E402

HERE = Path(__file__).parent


def scene(dim: int) -> dict:
    """The scene dict of the thesis's scene in ``dim`` dimensions."""
    depth = {2: [], 3: [0.3]}[dim]
    column = {2: [], 3: [0.1]}[dim]
    castle = {2: ([], []), 3: ([0.09], [0.21])}[dim]
    return {
        "name": f"thesis_scene_{dim}d",
        "domain": {"dim": dim, "lower": [0.0] * dim, "upper": [0.6, *depth, 0.3][: dim - 1]
                   + [0.3], "spacing": 0.01},
        "time": {"duration": 0.6, "frame_every": 0.02},
        "sand": {"porosity": 0.4, "permeability": 1e-9, "capillary_cohesion": 600.0,
                 "friction_angle": 30.0},
        "neighbors": {"backend": "jax" if dim == 2 else "numba"},
        "body": [
            {"material": "water", "shape": "box", "lower": [0.0] * dim,
             "upper": [0.1, *column, 0.2]},
            {"material": "sand", "shape": "box", "lower": [0.3, *castle[0], 0.0],
             "upper": [0.42, *castle[1], 0.12], "saturation": 0.05},
        ],
        "output": {"formats": ["npz"], "preview": True},
    }  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dim", type=int, choices=(2, 3), default=2)
    ap.add_argument("--out", default=None, help="the run's folder (default: a temporary one)")
    args = ap.parse_args()
    sc = load_scene(scene(args.dim))
    out = Path(args.out or tempfile.mkdtemp())
    result = driver.simulate(sc, out)
    frames = load_frames(out)
    t = np.array([f["t"] for f in frames])
    free = np.array([np.sum(np.where(f["kind"] == WATER, f["mass"], 0.0)) for f in frames])
    held = np.array([np.sum(np.where(f["kind"] == SAND, f["absorbed"], 0.0)) for f in frames])
    lo, hi = np.array(sc.cfg.lower), np.array(sc.cfg.upper)
    outside = nan = 0
    for f in frames:
        alive = f["kind"] > 0
        nan += int(np.isnan(f["x"][alive]).sum())
        outside += int(np.sum(~np.all((f["x"][alive] >= lo - 1e-6) & (f["x"][alive] <= hi + 1e-6),
                                      axis=-1)))  # fmt: skip
    porous = result.summary["diagnostics"]["porous"]
    print(f"{result.summary['particles']}, steps {result.summary['steps']}, dt "
          f"{sc.cfg.dt:.3g} s, {result.summary['ms_per_step']:.0f} ms/step; NaN: {nan}; outside "
          f"the box: {outside}; water conserved to "
          f"{abs(free[-1] + held[-1] - free[0] - held[0]) / (free[0] + held[0]):.2g}; absorbed "
          f"share at the end {held[-1] / (free[-1] + held[-1]):.3f}; released "
          f"{porous['released']}, emitted {porous['emitted']}")  # fmt: skip
    buf = io.BytesIO()
    view = View(sc.cfg.lower, sc.cfg.upper, sc.cfg.spacing, None)
    preview_figure(frames, view).savefig(buf, format="png", dpi=90)
    fig, (a, b) = plt.subplots(1, 2, figsize=(17, 3.6 * (args.dim - 1)), layout="constrained",
                               gridspec_kw={"width_ratios": [4.5, 1]})  # fmt: skip
    a.imshow(plt.imread(io.BytesIO(buf.getvalue())))
    a.axis("off")
    b.plot(t, held / (free + held))
    b.set(xlabel="t [s]", title="water the castle holds:\nabsorbed / all")
    fig.savefig(HERE / f"thesis_scene_{args.dim}d.png", dpi=110)


if __name__ == "__main__":
    main()
