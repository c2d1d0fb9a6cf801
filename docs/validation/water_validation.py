"""Water validation plots: 2D dam break against Martin & Moyce (n² = 2) and Koshizuka & Oka,
at two resolutions, and the settled hydrostatic tank. Writes dam_break.png and hydrostatic.png
beside this file and prints the figures.

    python docs/validation/water_validation.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from test_water_validation import (  # noqa: E402
    DATA,
    _kernel_average,
    dam_break_front,
    settled_tank,
)

from jaxsand.physics.water import tait_pressure  # noqa: E402


def dam_break() -> None:
    fig, ax = plt.subplots(figsize=(6, 4.2))
    for name, label, marker in [
        ("martin_moyce_n2_2.csv", "Martin & Moyce 1952, n² = 2", "o"),
        ("koshizuka_oka.csv", "Koshizuka & Oka 1996", "s"),
    ]:
        ref = np.loadtxt(DATA / name, delimiter=",", skiprows=1)
        ax.plot(ref[:, 0], ref[:, 1], marker, mfc="none", color="k", label=label)
    tt = np.linspace(1.0, 3.0, 50)
    for per_a, style in [(20, "-"), (40, "--")]:
        t, z, comp = dam_break_front(0.1, per_a)
        ax.plot(
            np.r_[0.0, t],
            np.r_[1.0, z],
            style,
            color="C0",
            label=f"jaxsand, a/Δx = {per_a} (max ρ/ρ0 − 1 = {comp:.3f})",
        )
        for name in ("martin_moyce_n2_2.csv", "koshizuka_oka.csv"):
            ref = np.loadtxt(DATA / name, delimiter=",", skiprows=1)
            sim = np.interp(tt, t, z)
            dev = sim / np.interp(tt, ref[:, 0], ref[:, 1]) - 1
            print(
                f"a/dx={per_a:3d} vs {name:24s} front deviation on 1<=T<=3: "
                f"min {100 * dev.min():+.1f} %, max {100 * dev.max():+.1f} %"
            )
    ax.fill_between(
        tt,
        0.9
        * np.interp(tt, *np.loadtxt(DATA / "martin_moyce_n2_2.csv", delimiter=",", skiprows=1).T),
        1.1
        * np.interp(tt, *np.loadtxt(DATA / "martin_moyce_n2_2.csv", delimiter=",", skiprows=1).T),
        color="0.85",
        label="±10 % of Martin & Moyce",
    )
    ax.set(
        xlabel="T = t √(2g/a)",
        ylabel="Z = z/a",
        xlim=(0, 3.5),
        ylim=(1, 5),
        title="2D dam break: surge front",
    )
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(HERE / "dam_break.png", dpi=120)


def hydrostatic() -> None:
    s, nbr, params, cfg, _, dx, energies = settled_tank()
    alive = np.asarray(s.alive)
    p_all = np.asarray(tait_pressure(s.rho, params.water.density, params.sound_speed, cfg.gamma))
    probe = _kernel_average(s, nbr, cfg, p_all)[alive]
    x, p = np.asarray(s.x)[alive], p_all[alive]
    rho0 = float(params.water.density)
    depth = float(np.asarray(s.mass).sum()) / (rho0 * 0.3)
    ref = rho0 * 9.81 * (depth - x[:, 1])
    p_bottom = rho0 * 9.81 * depth
    far = (x[:, 0] > 2 * dx) & (x[:, 0] < 0.3 - 2 * dx) & (x[:, 1] > 2 * dx)
    far &= x[:, 1] < depth - 2 * dx
    fig, (a1, a2, a3) = plt.subplots(1, 3, figsize=(12, 4))
    a1.plot(p / 1e3, x[:, 1], ".", ms=2, alpha=0.4, label="particles")
    a1.plot(probe / 1e3, x[:, 1], ".", ms=2, alpha=0.4, label="probe (kernel average)")
    yy = np.linspace(0, depth, 50)
    a1.plot(rho0 * 9.81 * (depth - yy) / 1e3, yy, "k-", label="ρ0 g (H − y)")
    a1.set(xlabel="p [kPa]", ylabel="y [m]", title="settled tank, H = 0.3 m")
    a1.legend(fontsize=7)
    sc = a2.scatter(
        x[:, 0], x[:, 1], c=(probe - ref) / p_bottom, s=6, cmap="coolwarm", vmin=-0.03, vmax=0.03
    )
    fig.colorbar(sc, ax=a2, label="(p_probe − ρ0 g (H − y)) / ρ0 g H")
    a2.set(aspect="equal", xlabel="x [m]", title="probe pressure error")
    a3.semilogy(np.arange(1, len(energies) + 1) * 0.05, energies, "o-")
    a3.set(xlabel="t after damping off [s]", ylabel="kinetic energy [J]", title="at rest")
    fig.tight_layout()
    fig.savefig(HERE / "hydrostatic.png", dpi=120)
    print(
        f"hydrostatic: probe error max {100 * np.max(np.abs(probe - ref)[far]) / p_bottom:.2f} %, "
        f"particle error max {100 * np.max(np.abs(p - ref)[far]) / p_bottom:.2f} % of ρ0 g H "
        f"(more than 2 spacings from walls and surface); first layer at "
        f"{np.mean(x[x[:, 1] < dx, 1]) / dx:.3f} Δx; kinetic energy {energies[0]:.2e} J -> "
        f"{energies[-1]:.2e} J over {0.05 * len(energies):.1f} s"
    )


if __name__ == "__main__":
    dam_break()
    hydrostatic()
