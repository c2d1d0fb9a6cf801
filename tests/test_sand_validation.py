"""Sand through the full step (jaxsand.pipeline) against external references.

Each test builds a scene through ``jaxsand.load_scene`` (a dict, as a user's TOML file would be),
runs it with ``rollout.advance`` and compares a measured observable with a number from outside the
code (the project's validation references, REFERENCES.md):

  §3 granular column collapse (Lube et al. 2005; Lajeunesse et al. 2005): runout and final height,
  §4 angle of repose of a heap built slowly (infinite-slope Mohr–Coulomb),
  §5 vertical cut in cohesive soil (Rankine / Culmann critical height H_c),
  and the properties every rigid / resting body must have: a thrown cohesive block stays rigid
  and keeps its angular momentum, a resting bed stays at rest, gradients match finite differences.

The scenes are coarse 2D (20 particles across a column, cuts of 12 and 32 layers) so that the
file runs in about four minutes on two CPU cores; the poured heaps of §4 need finer heaps than
that and run only with JAXSAND_SLOW=1. docs/validation/make_sand_plots.py runs the same cases,
finer, and draws the figures; that script uses the scene builders here, and the
observables (runout, height, flank angles) are fitting/observables.py's (tested on synthetic
deposits in tests/test_observables.py). Results and discussion: docs/validation/sand.md.

The scenes run the pair sums in JAX (``[neighbors] backend = "jax"``). At this resolution the
collapse of a cohesionless column depends on the last bit of the initial densities: the lattice
starts at exactly ρ0, where the sand pressure max(B((ρ/ρ0)^γ − 1), 0) switches on, and the
compiled loops (``jaxsand.backends.compiled``), which agree with the JAX sums to 2e-6
(tests/test_backends.py), round about half an ulp higher. Over four starts jittered by 1e-3 Δx,
the runout of the a = 0.5, φ = 30° column at 20 across was 0.69 ± 0.06 with the JAX sums and
0.49 ± 0.03 with the loops; the toe is that sensitive within the JAX code too
(``test_runout_decreases_with_friction_angle``).
"""

from __future__ import annotations

import functools
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fitting.observables import flank_angles, mean_distance, runout, top_height
from jaxsand import load_scene, pipeline
from jaxsand import rollout as ro
from jaxsand.core.errors import check
from jaxsand.core.params import Params
from jaxsand.core.state import FREE, SAND, State, release

pytestmark = pytest.mark.xdist_group("sand_validation")  # one worker runs each cached case once

G = 9.81
RHO_SAND = 1600.0

# ---------------------------------------------------------------------------------------------
# scenes and runs
# ---------------------------------------------------------------------------------------------


def sand_scene(
    upper,
    spacing,
    boxes,
    friction_angle=30.0,
    cohesion=0.0,
    sound_speed=None,
    dim=2,
    model="clusters",
):
    """A Scene of sand boxes [(lower, upper), ...] in the box [0, upper] (gravity along −y), with
    the sand ``model`` (SandConfig.model)."""
    data = {
        "domain": {"dim": dim, "lower": [0.0] * dim, "upper": list(upper), "spacing": spacing},
        "time": {"duration": 1.0, "frame_every": 1.0},
        "sand": {
            "density": RHO_SAND,
            "friction_angle": friction_angle,
            "cohesion": cohesion,
            "model": model,
        },
        "neighbors": {"backend": "jax"},  # see the module docstring
        "body": [
            {"material": "sand", "shape": "box", "lower": list(lo), "upper": list(hi)}
            for lo, hi in boxes
        ],
    }
    if sound_speed is not None:
        data["water"] = {"speed_of_sound": sound_speed}
    return load_scene(data)


def advance(
    state: State, nbrs, params: Params, cfg, duration: float, chunk: float = 0.1, callback=None
):
    """Run ``duration`` seconds in jitted chunks, checking the diagnostics flags after each;
    returns (state, nbrs)."""
    n_total = max(1, round(duration / cfg.dt))
    n_chunk = max(1, min(n_total, round(chunk / cfg.dt)))
    done = 0
    while done < n_total:
        n = min(n_chunk, n_total - done)
        state, nbrs, diag = ro.advance_jit(state, nbrs, params, cfg, n)
        check(diag, cfg, where=f"t = {(done + n) * cfg.dt:.3g} s")
        done += n
        if callback is not None:
            callback(done * cfg.dt, state, diag)
    return state, nbrs


def start(scene, damping: float = 0.0):
    """(initialized state, its neighbor list, params with the given damping) of a scene."""
    params = scene.params._replace(damping=jnp.float32(damping))
    state, nbrs, diag = ro.initialize_jit(scene.state, params, scene.cfg)
    check(diag, scene.cfg, where="initial state")
    return state, nbrs, params


def sand_positions(state: State) -> np.ndarray:
    """[n, d] float64 positions of the sand particles."""
    return np.asarray(state.x, np.float64)[np.asarray(state.kind) == SAND]


# ---------------------------------------------------------------------------------------------
# (a) granular column collapse (REFERENCES.md §3)
# ---------------------------------------------------------------------------------------------

COLLAPSE_L0 = 0.2  # column length [m]


@functools.cache
def column_collapse(
    aspect: float,
    friction_angle: float,
    n_across: int = 20,
    duration: float = 1.0,
    model: str = "clusters",
    jitter: int = 0,
):
    """Collapse of a column of length L0 and height a·L0 against the back wall x = 0 on the floor
    (rough: Coulomb friction μ = tan φ), from the lattice, or with ``jitter`` = k > 0 from the
    lattice moved by uniform offsets of up to 1e-3 Δx (seed k). Returns ((L∞ − L0)/L0, H∞/H0,
    final positions)."""
    l0, h0 = COLLAPSE_L0, aspect * COLLAPSE_L0
    dx = l0 / n_across
    scene = sand_scene(
        (l0 * (2.0 + 2.0 * aspect), 1.25 * h0),
        dx,
        [((0.0, 0.0), (l0, h0))],
        friction_angle=friction_angle,
        model=model,
    )
    if jitter:
        offset = np.random.default_rng(jitter).uniform(-1e-3, 1e-3, scene.state.x.shape) * dx
        alive = np.asarray(scene.state.alive)[:, None]
        x0 = scene.state.x + jnp.asarray(np.where(alive, offset, 0.0), scene.state.x.dtype)
        scene = scene._replace(state=scene.state._replace(x=x0))
    state, nbrs, params = start(scene)
    state, _ = advance(state, nbrs, params, scene.cfg, duration)
    x = sand_positions(state)
    return (runout(x, dx) - l0) / l0, top_height(x, dx) / h0, x


@pytest.mark.parametrize("aspect", [0.5, 1.0])
def test_column_collapse_runout_and_height(aspect):
    """(L∞ − L0)/L0 within [0.85·1.2a, 1.15·1.8a] (Lube 2005 1.2a; Lajeunesse 2005 1.8a); for
    a = 0.5 the top of the column is left intact, H∞ = H0 within 10 %. The toe of the a = 0.5
    deposit of this model hinges on the last bit of the initial state (module docstring): its
    runout is the mean over the lattice start and two starts jittered by 1e-3 Δx."""
    runs = [column_collapse(aspect, 30.0, jitter=k) for k in range(3 if aspect < 0.7 else 1)]
    rel_runout = float(np.mean([r[0] for r in runs]))
    rel_height = runs[0][1]
    assert 0.85 * 1.2 * aspect <= rel_runout <= 1.15 * 1.8 * aspect, rel_runout
    if aspect <= 0.7:
        assert abs(rel_height - 1.0) <= 0.10, rel_height
    else:
        assert rel_height < 1.0  # a tall column loses its top


def test_runout_decreases_with_friction_angle():
    """The deposit's mean distance from the back wall falls at each step of φ; the toe (the
    runout of the column test) falls from 25° to 35°. The toe alone does not order the steps of
    5°: with this model at 20 across it moves by up to 0.3 L0 between starts jittered by
    1e-3 Δx (25°: 0.72, 1.01, 0.91; 30°: 0.74, 0.74, 0.53; 35°: 0.43, 0.63, 0.60), while the mean
    distance moves by 2 mm against gaps of 4–10 mm (docs/model_notes.md)."""
    runs = [column_collapse(0.5, phi) for phi in (25.0, 30.0, 35.0)]
    means = [mean_distance(x) for _, _, x in runs]
    assert means[0] > means[1] > means[2], means
    assert runs[0][0] > runs[2][0], [r[0] for r in runs]


# ---------------------------------------------------------------------------------------------
# (b) angle of repose of a poured heap (REFERENCES.md §4)
# ---------------------------------------------------------------------------------------------


@functools.cache
def poured_heap(
    friction_angle: float,
    cohesion: float = 0.0,
    spacing: float = 0.005,
    n_batches: int = 20,
    batch=(6, 4),
    settle: float = 0.15,
):
    """A heap built slowly: ``n_batches`` small blocks of sand (batch = particles across, up) are
    set down at rest, one spacing above the crest, one every ``settle`` seconds, on the floor of
    a wide box; each runs down the flanks as a small avalanche. Returns (β_left, β_right) in
    degrees on the middle 60 % of each flank, and the final positions."""
    bw, bh = batch
    width = 0.6
    axis = 0.5 * width
    boxes = [
        (
            (axis - 0.5 * bw * spacing, k * bh * spacing),
            (axis + 0.5 * bw * spacing, (k + 1) * bh * spacing),
        )
        for k in range(n_batches)
    ]
    # the loader samples every batch (masses, supports); all but the first wait in the free pool
    scene = sand_scene(
        (width, n_batches * bh * spacing + 2 * spacing),
        spacing,
        boxes,
        friction_angle=friction_angle,
        cohesion=cohesion,
        sound_speed=10.0,
    )
    cfg = scene.cfg
    full = scene.state
    x_full = np.asarray(full.x)
    per = int(np.sum(np.asarray(full.kind) == SAND)) // n_batches
    waiting = np.zeros(cfg.capacity, bool)
    waiting[per : per * n_batches] = True
    state, nbrs, params = start(scene._replace(state=release(full, jnp.asarray(waiting))))
    for k in range(1, n_batches):
        state, nbrs = advance(state, nbrs, params, cfg, settle, chunk=settle)
        x = np.asarray(state.x)
        near = (np.asarray(state.kind) == SAND) & (np.abs(x[:, 0] - axis) < bw * spacing)
        crest = float(x[near, 1].max()) if near.any() else 0.0
        rows = np.arange(k * per, (k + 1) * per)
        new = x_full[rows] + np.array([0.0, crest + spacing - k * bh * spacing])
        state = state._replace(
            x=state.x.at[rows].set(jnp.asarray(new, state.x.dtype)),
            v=state.v.at[rows].set(0.0),
            kind=state.kind.at[rows].set(SAND),
            mass=state.mass.at[rows].set(full.mass[rows]),
            h=state.h.at[rows].set(full.h[rows]),
        )
    state, _ = advance(state, nbrs, params, cfg, 2 * settle)
    x = sand_positions(state)
    return flank_angles(x, spacing, axis), x


# The poured heaps take about a minute each on two cores, and a coarser heap (10 layers high) gives
# angles that are noise, so these run only with JAXSAND_SLOW=1; docs/validation/make_sand_plots.py
# (repose) runs the same cases and draws docs/validation/sand_repose.png. Measured (13-layer heaps,
# spacing 5 mm, a block every 0.15 s): β = 26.1°, 30.6°, 34.6° for φ = 25°, 30°, 35°, and 34.0°
# with c = 100 Pa at φ = 30°. With a block every 0.14 or 0.16 s instead: 24.8°, 33.1°, 37.4° (and
# 35.8° for φ = 35°): single flanks scatter by ±5°, the mean of the two by about ±2°.
slow = pytest.mark.skipif(
    not os.environ.get("JAXSAND_SLOW"), reason="poured heaps take ~1 min each; set JAXSAND_SLOW=1"
)


@slow
@pytest.mark.parametrize("phi", [25.0, 30.0, 35.0])
def test_angle_of_repose(phi):
    """|β − φ| <= 3° on the middle 60 % of the flanks (mean of the two) of a poured heap."""
    (left, right), _ = poured_heap(phi)
    beta = 0.5 * (left + right)
    assert abs(beta - phi) <= 3.0, (left, right)


@slow
def test_repose_angle_grows_with_friction_and_cohesion():
    betas = [np.mean(poured_heap(phi)[0]) for phi in (25.0, 30.0, 35.0)]
    cohesive = np.mean(poured_heap(30.0, cohesion=COHESION_HEAP)[0])
    assert cohesive > betas[1], (cohesive, betas[1])
    assert betas[0] < betas[1] < betas[2], betas


# cohesion of the steeper heap: c / (ρ g H) ≈ 0.1 for the ~0.07 m heap
COHESION_HEAP = 100.0


# ---------------------------------------------------------------------------------------------
# (c) vertical cut in cohesive sand (REFERENCES.md §5)
# ---------------------------------------------------------------------------------------------


def critical_height_cohesion(friction_angle: float, critical_height: float) -> float:
    """Cohesion c [Pa] for which H_c = (4c/γ) tan(45° + φ/2) (Rankine / Culmann), γ = ρ g."""
    kp = math.tan(math.radians(45.0 + 0.5 * friction_angle))
    return RHO_SAND * G * critical_height / (4.0 * kp)


CUT_SPACING = 0.005
CUT_HC_LAYERS = 20  # H_c in particle layers


@functools.cache
def vertical_cut(
    friction_angle: float,
    fraction: float,
    duration: float,
    hc_layers: int = CUT_HC_LAYERS,
    spacing: float = CUT_SPACING,
    model: str = "clusters",
):
    """A block of cohesive sand against the left wall with a free vertical face on the right, of
    height fraction · H_c (H_c = hc_layers spacings). Returns (largest displacement of a face
    particle, of any particle, drop of the top edge: all in spacings; initial and final
    positions)."""
    dx = spacing
    h_c = hc_layers * dx
    c = critical_height_cohesion(friction_angle, h_c)
    height = round(fraction * hc_layers) * dx
    width = round(0.8 * height / dx) * dx + 4 * dx  # wider than the Culmann wedge
    scene = sand_scene(
        (width + 1.5 * height + 0.05, 1.2 * height),
        dx,
        [((0.0, 0.0), (width, height))],
        friction_angle=friction_angle,
        cohesion=c,
        model=model,
    )
    x0 = np.asarray(scene.state.x, np.float64)[np.asarray(scene.state.kind) == SAND]
    face = x0[:, 0] > width - dx
    state, nbrs, params = start(scene)
    state, _ = advance(state, nbrs, params, scene.cfg, duration)
    x = sand_positions(state)
    disp = np.linalg.norm(x - x0, axis=1) / dx
    drop = (x0[:, 1].max() - x[:, 1].max()) / dx
    return float(disp[face].max()), float(disp.max()), float(drop), x0, x


@pytest.mark.parametrize("phi", [30.0, 15.0])
def test_vertical_cut_below_critical_height_stands(phi):
    """0.6 H_c stands for 1 s: no face particle moves more than one spacing."""
    face, _, _, _, _ = vertical_cut(phi, 0.6, 1.0)
    assert face <= 1.0, face


@pytest.mark.parametrize("phi", [30.0, 15.0])
def test_vertical_cut_above_critical_height_collapses(phi):
    """1.6 H_c collapses: within 0.3 s its face has moved by many spacings and its top dropped."""
    face, _, drop, _, _ = vertical_cut(phi, 1.6, 0.3)
    assert face > 5.0 and drop > 1.0, (face, drop)


# ---------------------------------------------------------------------------------------------
# (d) a thrown cohesive block through the full step
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("x64", [False, True])
def test_thrown_spinning_cohesive_block_stays_rigid(x64):
    """A cohesive block thrown with a spin, in free flight through the full step (densities,
    pressure, yield test, clusters, walls far away): one rigid cluster at every step; pair
    distances kept to 1e-4 relative (float32 positions near 1 m round at 6e-8 m a step; 1e-9 in
    float64) and the angular momentum about the centre of mass kept."""
    dx, duration = 0.05, 0.3
    tol = 1e-9 if x64 else 1e-4
    with jax.enable_x64(x64):
        scene = sand_scene(
            (3.0, 3.0), dx, [((1.0, 1.5), (1.3, 1.7))], cohesion=1.0e5, sound_speed=20.0
        )
        scene = (
            scene._replace(state=_to64(scene.state), params=_to64(scene.params)) if x64 else scene
        )
        state, nbrs, params = start(scene)
        sand = np.asarray(state.kind) == SAND
        x0 = np.asarray(state.x, np.float64)[sand]
        m = np.asarray(state.mass, np.float64)[sand]
        com = (m[:, None] * x0).sum(0) / m.sum()
        v_com, omega = np.array([0.8, 1.5]), 3.0
        v0 = v_com + omega * np.stack([-(x0[:, 1] - com[1]), x0[:, 0] - com[0]], -1)
        state = state._replace(
            v=state.v.at[np.flatnonzero(sand)].set(jnp.asarray(v0, state.v.dtype))
        )
        cfg = scene.cfg
        step = jax.jit(lambda s, nb: pipeline.step(s, nb, params, cfg))
        n = round(duration / cfg.dt)
        rigid, clusters = [], []
        for _ in range(n):
            state, nbrs, diag = step(state, nbrs)
            rigid.append(int(diag["sand"].n_rigid))
            clusters.append(int(diag["sand"].n_clusters))
        check(diag, cfg)
        x = sand_positions(state)
        v = np.asarray(state.v, np.float64)[sand]

    def ang_mom(x, v):
        c = (m[:, None] * x).sum(0) / m.sum()
        vc = (m[:, None] * v).sum(0) / m.sum()
        r, u = x - c, v - vc
        return float(np.sum(m * (r[:, 0] * u[:, 1] - r[:, 1] * u[:, 0])))

    def dists(x):
        return np.linalg.norm(x[:, None] - x[None], axis=-1)[np.triu_indices(len(x), 1)]

    assert min(rigid) == sand.sum() and set(clusters) == {1}
    com_t = (m[:, None] * x).sum(0) / m.sum()
    assert com_t[0] - com[0] > 0.2  # it flew
    assert np.abs(dists(x) / dists(x0) - 1.0).max() < tol
    l0 = ang_mom(x0, v0)
    assert abs(ang_mom(x, v) - l0) < tol * abs(l0)
    # the centre of mass follows the parabola of symplectic Euler under gravity
    t = n * cfg.dt
    expected = com + v_com * t + np.array([0.0, -G]) * cfg.dt**2 * n * (n + 1) / 2
    np.testing.assert_allclose(com_t, expected, atol=10 * tol)


# ---------------------------------------------------------------------------------------------
# (e) a bed at rest stays at rest
# ---------------------------------------------------------------------------------------------


def test_sand_bed_stays_at_rest():
    """A bed filling the width of the box, once settled under its own weight (0.2 s), moves by no
    more than 0.1 spacing in the next 2 s."""
    dx = 0.005
    width, depth = 24 * dx, 8 * dx
    scene = sand_scene((width, 2.0 * depth), dx, [((0.0, 0.0), (width, depth))])
    state, nbrs, params = start(scene)
    x_init = sand_positions(state)
    state, nbrs = advance(state, nbrs, params, scene.cfg, 0.2)
    x_settled = sand_positions(state)
    rigid = []
    state, _ = advance(
        state,
        nbrs,
        params,
        scene.cfg,
        2.0,
        chunk=0.25,
        callback=lambda t, s, d: rigid.append(int(d["sand"].n_rigid)),
    )
    x = sand_positions(state)
    assert np.linalg.norm(x - x_settled, axis=1).max() <= 0.1 * dx
    # the settling itself is the compression under the weight: small
    assert np.linalg.norm(x_settled - x_init, axis=1).max() <= 0.5 * dx
    assert rigid[-1] == len(x)


# ---------------------------------------------------------------------------------------------
# (f) gradients through a small collapse
# ---------------------------------------------------------------------------------------------


def _to64(tree):
    return jax.tree.map(
        lambda a: jnp.asarray(a, jnp.float64) if jnp.issubdtype(a.dtype, jnp.floating) else a,
        tree,
    )


def test_gradients_of_runout_and_profile_match_finite_differences():
    """d(runout)/dφ, d(runout)/dc and the same for a deposit-profile loss, by reverse mode
    through 450 steps (0.1 s) of a small collapse with Config.smooth_yield, against central
    differences (within 10 %)."""
    with jax.enable_x64(True):
        dx = 0.01
        scene = sand_scene((0.3, 0.12), dx, [((0.0, 0.0), (0.08, 0.08))], cohesion=40.0)
        cfg = scene.cfg.replace(sand={"smooth_yield": True})
        params = scene.params._replace(
            sand=scene.params.sand._replace(yield_temperature=jnp.float32(30.0))
        )
        params = _to64(params)
        state, nbrs, _ = ro.initialize_jit(_to64(scene.state), params, cfg)
        sand = state.kind == SAND
        m = jnp.where(sand, state.mass, 0.0)
        bins = jnp.arange(0.0, 0.3, dx) + 0.5 * dx
        x_init = state.x
        target = (
            jnp.sum(
                m[:, None]
                / RHO_SAND
                * jnp.exp(-0.5 * ((bins - x_init[:, :1]) / dx) ** 2)
                / (np.sqrt(2 * np.pi) * dx),
                axis=0,
            )
            * 0.8
        )
        n_steps = 450

        def observables(phi, coh):
            p = params._replace(sand=params.sand._replace(friction_angle=phi, cohesion=coh))
            s, _, diag = ro.advance(state, nbrs, p, cfg, n_steps)
            x = jnp.where(sand, s.x[:, 0], -1.0)
            tau = 0.5 * dx  # a smooth maximum: the runout
            front = tau * jax.scipy.special.logsumexp(jnp.where(sand, x / tau, -jnp.inf))
            # deposit profile: area per unit width, Σ V_i K(x − x_i), against a target profile
            depth = jnp.sum(
                m[:, None]
                / RHO_SAND
                * jnp.exp(-0.5 * ((bins - s.x[:, :1]) / dx) ** 2)
                / (np.sqrt(2 * np.pi) * dx),
                axis=0,
            )
            loss = jnp.sum((depth - target) ** 2) / jnp.sum(target**2)
            return jnp.stack([front, loss]), diag["sand"].n_rigid

        fwd = jax.jit(observables)
        jac = jax.jit(jax.jacrev(lambda a, b: observables(a, b)[0], argnums=(0, 1)))
        phi0, c0 = params.sand.friction_angle, params.sand.cohesion
        g_phi, g_c = (np.asarray(g) for g in jac(phi0, c0))
        for k, (g, eps) in enumerate(((g_phi, 1e-8), (g_c, 1e-6))):
            args_p, args_m = [phi0, c0], [phi0, c0]
            args_p[k] = args_p[k] + eps
            args_m[k] = args_m[k] - eps
            (fp, _), (fm, _) = fwd(*args_p), fwd(*args_m)
            fd = (np.asarray(fp) - np.asarray(fm)) / (2 * eps)
            for j, name in enumerate(("runout", "profile loss")):
                scale = abs(fd[j]) * abs(float(args_p[k]))
                assert scale > 1e-6, f"{name} must depend on parameter {k}"
                assert abs(g[j] - fd[j]) <= 0.10 * abs(fd[j]), (name, k, g[j], fd[j])


# ---------------------------------------------------------------------------------------------
# the step with sand compiles once per Config
# ---------------------------------------------------------------------------------------------


def test_sand_step_compiles_once_for_new_params():
    scene = sand_scene((0.3, 0.1), 0.01, [((0.0, 0.0), (0.06, 0.06))])
    fn = jax.jit(ro.advance, static_argnames=("cfg", "n_steps"))
    s0, nbrs, _ = ro.initialize_jit(scene.state, scene.params, scene.cfg)
    a = jax.block_until_ready(fn(s0, nbrs, scene.params, scene.cfg, 20))
    size = fn._cache_size()
    p2 = scene.params._replace(
        sand=scene.params.sand._replace(
            friction_angle=jnp.float32(0.7), cohesion=jnp.float32(200.0)
        )
    )
    b = jax.block_until_ready(fn(s0, nbrs, p2, scene.cfg, 20))
    assert fn._cache_size() == size
    assert not np.allclose(np.asarray(a[0].x), np.asarray(b[0].x))
    assert np.all(np.asarray(a[0].kind)[np.asarray(s0.kind) == FREE] == FREE)
