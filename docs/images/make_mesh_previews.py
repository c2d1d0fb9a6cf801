"""Draw the particle sets of the sand duck and the sand bunny (the mesh bodies of
examples/sand_duck_water.toml and examples/sand_bunny.toml) and print their volumes against the
hole-filled volumes of the meshes.

    python docs/images/make_mesh_previews.py    # writes docs/images/sand_{duck,bunny}_particles.png
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxsand.core.state import SAND
from jaxsand.io import frame_from_state
from jaxsand.render import View, preview
from jaxsand.scene import load_scene

ROOT = Path(__file__).resolve().parents[2]

for name, example in (("duck", "sand_duck_water"), ("bunny", "sand_bunny")):
    scene = load_scene(ROOT / "examples" / f"{example}.toml")
    frame = frame_from_state(scene.state, 0.0)
    sand = frame["kind"] == SAND
    frame = {k: (v[sand] if np.ndim(v) else v) for k, v in frame.items()}
    cfg = scene.cfg
    volume = int(sand.sum()) * cfg.spacing**3
    mesh = scene.meshes[0]
    print(
        f"{name}: {int(sand.sum())} particles at {cfg.spacing * 1e3:g} mm, volume "
        f"{volume * 1e6:.1f} cm³; hole-filled mesh {mesh.volume * 1e6:.1f} cm³ "
        f"({mesh.holes} holes closed): {100 * (volume / mesh.volume - 1):+.1f} %"
    )
    preview(
        [frame],
        ROOT / "docs" / "images" / f"sand_{name}_particles.png",
        View(cfg.lower, cfg.upper, cfg.spacing),
    )
