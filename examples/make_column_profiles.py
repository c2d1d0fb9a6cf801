"""Write examples/column_profiles.csv: the surface height of sand_column_fit_2d.toml run at
φ = 32°, c = 80 Pa and 1.5 times its resolution, at 0.1, 0.2, 0.3 and 0.4 s, sampled every
2.5 mm as a profilometer would read it (the top of the highest particle within a spacing of the
point, 0 where there is none), in the CSV format of ``fitting.targets`` (a synthetic target: a
simulation, not a measurement). Fit it with

    jaxsand fit examples/sand_column_fit_2d.toml --target examples/column_profiles.csv \
        --params friction_angle,cohesion
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import tomllib

from fitting.targets import write_csv
from jaxsand import driver, load_scene
from jaxsand.core.state import SAND

HERE = Path(__file__).parent
text = (HERE / "sand_column_fit_2d.toml").read_text()
data = tomllib.loads(text)
data["domain"]["spacing"] = data["domain"]["spacing"] / 1.5
data["sand"].update(friction_angle=32.0, cohesion=80.0)
data["output"] = {"formats": ["npz"], "preview": False}
out = Path(tempfile.mkdtemp())
result = driver.simulate(load_scene(data), out, progress=False)
x = np.arange(0.0, 0.5 + 1e-9, 0.0025)
frames = result.frames[1:]
dx = data["domain"]["spacing"]


def surface(frame) -> np.ndarray:
    """The height of the sand's top surface above each point of x [m]."""
    p = frame["x"][frame["kind"] == SAND]
    near = np.abs(p[None, :, 0] - x[:, None]) <= dx
    return np.where(
        near.any(axis=1), np.max(np.where(near, p[None, :, 1], 0.0), axis=1) + dx / 2, 0
    )


heights = np.stack([[surface(f) for f in frames]])
write_csv(HERE / "column_profiles.csv", ("sand",), [f["t"] for f in frames], x, heights,
          source="jaxsand: sand_column_fit_2d.toml at phi 32 deg, c 80 Pa, spacing 2.87 mm "
          "(1.5x), examples/make_column_profiles.py; a simulation, not a measurement")  # fmt: skip
print("wrote", HERE / "column_profiles.csv")
