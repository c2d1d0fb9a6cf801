"""A saturated column under a head (acceptance c): the permeameter of tests/test_porous_darcy.py,
drawn. Heads of 0 to 0.2 m of water over a sample 0.2 m long, at κ = 1e-9 m² and κ = 1e-10 m².

Draws docs/validation/darcy.png: (left) the interior's flow potential Φ = p + ρ_w g z against z
for each head at κ = 1e-9 m²; (right) the measured mass flux against Darcy's (κ/μ) ΔP/L, and
against the model's law λ (κ/μ) ΔΦ/L, for both κ. Writes docs/validation/darcy.json.
Usage: python docs/validation/darcy.py
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE.parents[1] / "tests"))

from test_porous_darcy import KAPPA, run_permeameter  # noqa: E402
from test_porous_imbibition import strip_rows  # noqa: E402

HEADS = (0.0, 0.05, 0.1, 0.2)


def main() -> None:
    lam = float(strip_rows(rows=15)[0][7])
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 4.2))
    results = {"lambda": lam, "runs": []}
    for kappa, marker in ((KAPPA, "o"), (KAPPA / 10, "s")):
        for k, head in enumerate(HEADS):
            r = run_permeameter(head, kappa=kappa, steps=3000 if kappa == KAPPA else 20000)
            if kappa == KAPPA:
                ax0.plot(r.pot, r.z, ".", ms=3, color=f"C{k}", label=f"H_w = {head} m")
            face = "none" if marker == "s" else None
            ax1.plot(r.law, r.flux_out, marker, color=f"C{k}", mfc=face)
            results["runs"].append({
                "permeability": kappa, "head": head, "fill_top": r.fill_top,
                "flux_in": r.flux_in, "flux_out": r.flux_out, "darcy": r.law,
                "model_law": lam * r.local, "ratio_darcy": r.flux_out / r.law,
                "ratio_model": r.flux_out / (lam * r.local),
            })  # fmt: skip
    top = max(run["darcy"] for run in results["runs"])
    line = np.array([0.0, 1.1 * top])
    ax1.plot(line, line, "k-", lw=0.8, label="Darcy, (κ/μ) ΔP/L")
    ax1.plot(line, lam * line, "k:", lw=0.8, label=f"λ x Darcy, λ = {lam:.3f}")
    ax1.set(xscale="log", yscale="log", xlabel="ρ_w (κ/μ) ΔP/L [kg/(m² s)]",
            ylabel="measured ρ_w q [kg/(m² s)]",
            title="flux (circles κ = 1e-9 m², squares 1e-10 m²)")  # fmt: skip
    ax1.legend(fontsize=8)
    ax0.set(xlabel="Φ = p + ρ_w g z [Pa]", ylabel="z [m]",
            title="the interior's potential, κ = 1e-9 m²")  # fmt: skip
    ax0.legend(fontsize=8)
    fig.suptitle("a saturated sand column under a head of water (constant-head permeameter)")
    fig.tight_layout()
    fig.savefig(HERE / "darcy.png", dpi=120)
    (HERE / "darcy.json").write_text(json.dumps(results, indent=1))
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
