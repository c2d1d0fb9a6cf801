"""Horizontal imbibition (acceptance b; ../shared/validation REFERENCES.md §6): the runs of
tests/test_porous_imbibition.py, drawn. A dry sand strip 3 particles tall drinks from a pool at its
end, at κ = 2e-10 m² over 5.2 s and at κ = 2e-9 m² over 1.05 s (the same κt).

Draws docs/validation/imbibition.png: (left) the strip's column saturations s/s0 against
x/√(D t), with the model's law D = (κ k_c/μ) Σ_r λ_r / Σ_r φ_r (``strip_law``), over the erfc of
the continuum solution; (right) the wetted length and the cumulative infiltration against t
(log-log) with √t lines. Writes docs/validation/imbibition.json (the fitted exponents and D).
Usage: python docs/validation/imbibition.py
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from scipy.special import erfc  # noqa: E402

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE.parents[1] / "tests"))

from test_porous_imbibition import (  # noqa: E402
    DX,
    K_C,
    KAPPA,
    MU,
    POOL,
    Imbibition,
    run_imbibition,
    strip_law,
    strip_profiles,
)


def main() -> None:
    law = strip_law() * K_C / MU
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 4.2))
    results = {"D_per_kappa_kc_over_mu": strip_law(), "runs": []}
    for kappa, chunks, colour in ((KAPPA / 10, 5, "C0"), (KAPPA, 1, "C3")):
        frames, scene = run_imbibition(kappa, chunks)
        run = Imbibition(frames, scene.cfg.dt)
        prof = strip_profiles(frames)
        x = (np.arange(prof.shape[1]) + 0.5) * DX
        for k in range(prof.shape[0] // 4, prof.shape[0], prof.shape[0] // 4):
            xi = x / np.sqrt(law * kappa * run.t[k])
            ax0.plot(xi, prof[k] / prof[k, 0], ".", color=colour, ms=3)
        ax1.loglog(run.t, run.x_f, "-", color=colour, label=f"wetted length, κ = {kappa:g} m²")
        ax1.loglog(run.t, run.infiltration / 40.0, "--", color=colour,
                   label="infiltration I / 40 kg/m")  # fmt: skip
        ref = run.x_f[-1] * np.sqrt(run.t / run.t[-1])
        ax1.loglog(run.t, ref, ":", color="k", lw=0.8)
        results["runs"].append({
            "permeability": kappa, "face_saturation": float(run.s0[-1]),
            "n_wetted_length": run.n_length, "n_infiltration": run.n_infiltration,
            "diffusivity_fit": run.diffusivity, "diffusivity_law": law * kappa,
            "wetted_length_end": float(run.x_f[-1]), "t_end": float(run.t[-1]),
        })  # fmt: skip
    xi = np.linspace(0, 3, 100)
    ax0.plot(xi, erfc(xi / 2), "k-", label="erfc(x / 2√(Dt))")
    ax0.set(xlabel="x / √(D t)", ylabel="s / s0", title="strip profiles (dots: runs, 3 times each)")
    ax0.legend()
    ax1.set(xlabel="t [s]", ylabel="[m]", title="wetted length (at s0/2) and infiltration; ⋯ √t")
    ax1.legend(fontsize=7)
    fig.suptitle(
        f"horizontal imbibition from a pool at x = {POOL} m (D = κ k_c/(μ φ) x strip factor)"
    )
    fig.tight_layout()
    fig.savefig(HERE / "imbibition.png", dpi=120)
    (HERE / "imbibition.json").write_text(json.dumps(results, indent=1))
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
