"""Sand step benchmark: a 3D granular column collapse of ~38,000 particles, against a water step
of the same size (the same column made of water).

Scene: box 1.2 × 0.3 × 0.5 m, column 0.3 × 0.3 × 0.33 m against the x = 0 wall, spacing 0.0092 m
(33 × 32 × 36 = 38,016 particles), φ = 30°, support 2 spacings (the 3D default), float32. For each
material: compile, run ``--warmup`` steps so the collapse develops, then time ``--chunks`` chunks
of ``--chunk`` steps (neighbor rebuilds included as they fall) and print the median ms per step.
Then, on the same frozen sand state, one step of each material jitted alone (no rebuild), and the
parts of the sand step, so that the ratio sand / water can be read with and without the rebuilds.

    python benchmarks/sand_step.py                     # the default backend (compiled loops)
    python benchmarks/sand_step.py --backend jax       # both materials on the JAX pair sums
    python benchmarks/sand_step.py --model clusters    # the thesis's switch and rigid clusters
    python benchmarks/sand_step.py --spacing 0.02      # ~3,400 particles, a quick look

The compiled loops (``jaxsand.backends.compiled``) run every pair pass of both materials: the
neighbor build, the densities, the wall images, the water forces and the sand law's passes; the
clusters model's cluster search is JAX code.
"""

from __future__ import annotations

import argparse
import resource
import time

import jax
import jax.numpy as jnp
import numpy as np
from timing import develop, timed_chunks

from jaxsand import load_scene, pipeline
from jaxsand.core.params import BACKENDS, SAND_MODELS
from jaxsand.core.state import SAND, WATER
from jaxsand.physics import water
from jaxsand.physics.sand import clusters, elastoplastic, law, stage
from jaxsand.sph import neighbors


def column_scene(material: str, spacing: float, backend: str, model: str) -> dict:
    return {
        "name": f"bench_{material}_column_3d",
        "domain": {
            "dim": 3,
            "lower": [0.0, 0.0, 0.0],
            "upper": [1.2, 0.3, 0.5],
            "spacing": spacing,
        },
        "time": {"duration": 1.0, "frame_every": 0.1},
        "sand": {"density": 1600.0, "friction_angle": 30.0, "cohesion": 0.0, "model": model},
        "body": [
            {
                "material": material,
                "shape": "box",
                "lower": [0.0, 0.0, 0.0],
                "upper": [0.3, 0.3, 0.33],
            }
        ],
        "neighbors": {"backend": backend},
        "output": {"formats": [], "preview": False},
    }


def timed(fn, *args, reps: int = 5) -> float:
    """Median wall time [ms] of a jitted call (compiled first)."""
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def rollout(material, spacing, warmup: int, chunk: int, chunks: int, loop: str, model: str):
    scene = load_scene(column_scene(material, spacing, loop, model))
    params = scene.params
    sim, cfg, compile_s = develop(scene, chunk, warmup)
    (state, nbrs), ms, spread, diags = timed_chunks(sim, params, cfg, chunk, chunks)
    rebuilds = sum(int(d["neighbors"].rebuilds) for d in diags)
    last = diags[-1].get("sand")
    if model == "clusters" and last is not None:
        sand_state = f"{int(last.n_rigid)} rigid in {int(last.n_clusters)} clusters"
    else:
        sand_state = "" if last is None else f"{int(last.n_yielding)} on the yield cone"
    return dict(
        scene=scene,
        cfg=cfg,
        state=state,
        nbrs=nbrs,
        particles=int(np.sum(np.asarray(state.alive))),
        K=cfg.neighbors.capacity,
        ms=ms,
        spread=spread,
        rebuild_every=chunk * chunks / max(rebuilds, 1),
        sand_state=sand_state,
        compile_s=compile_s,
        t=(warmup + chunk * chunks) * cfg.dt,
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spacing", type=float, default=0.0092)
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--chunk", type=int, default=20)
    ap.add_argument("--chunks", type=int, default=10)
    ap.add_argument("--backend", choices=BACKENDS, default="numba")
    ap.add_argument("--model", choices=SAND_MODELS, default=SAND_MODELS[0])
    args = ap.parse_args()
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, float32, {args.backend}, "
          f"sand model {args.model}")  # fmt: skip
    runs = {
        m: rollout(m, args.spacing, args.warmup, args.chunk, args.chunks, args.backend, args.model)
        for m in ("sand", "water")
    }
    s, w = runs["sand"], runs["water"]
    print("| material | particles | K | ms/step (median) | min–max | rebuild every | t [s] |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for m, r in runs.items():
        print(
            f"| {m} | {r['particles']} | {r['K']} | {r['ms']:.0f} | {r['spread'][0]:.0f}–"
            f"{r['spread'][1]:.0f} | {r['rebuild_every']:.1f} steps | {r['t']:.3f} |"
        )
    print(f"sand / water, rollouts: {s['ms'] / w['ms']:.2f}; sand: {s['sand_state']}")

    # one step without rebuild on the same (developed) sand state, and its parts
    scene, state, nbrs, cfg = s["scene"], s["state"], s["nbrs"], s["cfg"]
    params = scene.params
    nbr = nbrs.nbr
    as_water = state._replace(kind=jnp.where(state.kind == SAND, WATER, state.kind))
    step = jax.jit(lambda q, c: pipeline.step(q, nbrs, params, c), static_argnums=1)
    t_sand, t_water = timed(step, state, cfg), timed(step, as_water, cfg.replace(water=True))
    images = water.wall_images(state, cfg)
    rho = water.density(state, nbr, images, params, cfg)
    p = law.sand_pressure(rho, params, cfg)
    a_other = jnp.zeros_like(state.x).at[:, cfg.dim - 1].set(-params.gravity)
    rigid = state.kind == SAND
    sig = jnp.zeros(state.x.shape + (cfg.dim,), state.x.dtype)
    parts = {
        "density summation (both)": lambda q: water.density(q, nbr, images, params, cfg),
        "water force pass (water)": lambda q: water.water_acceleration(
            q._replace(kind=as_water.kind), nbr, images, rho, p, params, cfg
        ),
    }
    if args.model == "clusters":
        parts |= {
            "sand stage (sand)": lambda q: stage.sand_forces(
                q, nbr, images, rho, a_other, params, cfg
            ),
            "  pressure + confining pressure": lambda q: stage.pressure_terms(q, nbr, rho, p, cfg),
            "  velocity gradient (eq. 9)": lambda q: stage.velocity_gradient(q, nbr, rho, cfg),
            "  stress divergence (eqs. 19-20)": lambda q: stage.stress_divergence_acceleration(
                q, nbr, rho, sig, cfg
            ),
            "  rigid clusters": lambda q: clusters.rigid_clusters(q, nbr, rigid, cfg),
        }
    else:
        parts |= {
            "sand stage (sand)": lambda q: elastoplastic.elastoplastic_forces(
                q, nbr, images, a_other, params, cfg
            ),
            "  momentum balance with the wall images": lambda q: elastoplastic.stress_acceleration(
                q, nbr, images, q.stress, params, cfg
            ),
            "  velocity gradient with the wall images": lambda q: elastoplastic.velocity_gradient(
                q, nbr, images, q.v, params, cfg
            ),
        }
    parts["neighbor rebuild (both)"] = lambda q: neighbors.build(q.x, q.alive, cfg)
    print(
        f"one step, no rebuild: sand {t_sand:.0f} ms, water {t_water:.0f} ms, "
        f"ratio {t_sand / t_water:.2f}"
    )
    print("| part | ms |")
    print("|---|---:|")
    for name, fn in parts.items():
        print(f"| {name} | {timed(jax.jit(fn), state, reps=3):.0f} |", flush=True)
    print(
        f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB; "
        f"compile sand {s['compile_s']:.0f} s, water {w['compile_s']:.0f} s"
    )


if __name__ == "__main__":
    main()
