"""Horizontal imbibition (REFERENCES.md §6 of the validation references; acceptance b): a dry sand
strip on the floor drinks from a pool at its end. With Ψ = k_c (1 − s) the porous stage is linear
diffusion of saturation, φ ∂s/∂t = (κ k_c/μ) ∂²s/∂x², whose solution from a wetted face at s0 is s =
s0 erfc(x/(2√(Dt))): the wetted length and the cumulative infiltration grow as √t, the front at s0/2
sits at x_f = 2 erfc⁻¹(1/2) √(Dt), and D = κ k_c/(μ φ) times the SPH Laplacian's factor for a strip
a few particles thick (``strip_law``; docs/model_notes.md derives it)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import erfcinv

from fitting.profiles import wetting_depth
from jaxsand import load_scene
from jaxsand import rollout as ro
from jaxsand.core.errors import check
from jaxsand.core.params import with_leaf
from jaxsand.core.state import SAND
from jaxsand.scene.bodies import lattice_density
from jaxsand.sph import kernels
from jaxsand.sph.kernels import ETA2

DX, ROWS = 0.01, 3
POOL, END = 0.2, 0.6  # the pool fills [0, POOL], the strip [POOL, END]
K_C, PHI0, MU = 4000.0, 0.4, 1.0e-3
KAPPA = 2.0e-9  # m²; the slow run has KAPPA / 10
CHUNK, SAVE = 2000, 100  # steps of one compiled rollout, steps between frames
FRONT = 2.0 * float(erfcinv(0.5))  # x_f / √(Dt) at s = s0/2

pytestmark = pytest.mark.xdist_group("porous_imbibition")  # one worker runs the cached runs once


def imbibition_scene(kappa: float = KAPPA) -> dict:
    """The pool and the dry strip, ROWS particles tall; k_c ≫ ρ_w g H (4000 Pa against 300 Pa) so
    the flow is along the strip; a soft speed of sound (the pool barely moves) for a long dt."""
    height = ROWS * DX
    return {
        "domain": {"dim": 2, "lower": [0.0, 0.0], "upper": [END, 2 * height], "spacing": DX},
        "time": {"duration": 1.0, "frame_every": 0.1},
        "water": {"speed_of_sound": 5.0},
        "sand": {
            "porosity": PHI0,
            "permeability": kappa,
            "capillary_pressure": K_C,
            "cohesion": 400.0,
        },  # fmt: skip
        "neighbors": {"backend": "jax"},
        "body": [
            {"material": "water", "shape": "box", "lower": [0.0, 0.0], "upper": [POOL, height]},
            {"material": "sand", "shape": "box", "lower": [POOL, 0.0], "upper": [END, height]},
        ],
    }


def strip_rows(rows: int = ROWS, spacing: float = DX, support: float = 3.0):
    """(λ [rows], φ [rows]) of a strip ``rows`` particles thick on the initial lattice:
    λ_r = Σ_j V_j (−F_ij) x_ij,x² r²/(r² + η h_s²), the factor of the model's Laplacian along the
    strip (1 in a full support; a row sees no neighbors above the strip's top or below its
    floor), and φ_r, the porosity of eq. (24) from the sand density with the floor's mirror
    images. Lattice sums in NumPy over the kernel alone."""
    h = support * spacing
    mass = 1600.0 / lattice_density(spacing, h, 2)
    vol = mass / 1600.0
    reach = int(np.ceil(support))
    pts = np.array([(i * spacing, (q + 0.5) * spacing)
                    for i in range(-reach, reach + 1) for q in range(rows)])  # fmt: skip
    lam, phi = [], []
    for r in range(rows):
        d = pts - np.array([0.0, (r + 0.5) * spacing])
        r2 = np.sum(d * d, axis=1)
        near = (r2 > 0) & (r2 < h * h)
        f = np.asarray(kernels.grad_w_factor(np.sqrt(r2[near]), h, 2), np.float64)
        reg = r2[near] / (r2[near] + ETA2 * (0.5 * h) ** 2)
        lam.append(np.sum(vol * (-f) * d[near, 0] ** 2 * reg))
        both = np.concatenate([pts, pts * np.array([1.0, -1.0])])  # the floor's images
        dist = np.linalg.norm(both - np.array([0.0, (r + 0.5) * spacing]), axis=1)
        rho = np.sum(mass * np.asarray(kernels.w(dist, h, 2), np.float64))
        phi.append(1.0 - (1.0 - PHI0) * min(rho / 1600.0, 1.0))
    return np.array(lam), np.array(phi)


def strip_law(rows: int = ROWS) -> float:
    """D/(κ k_c/μ) of the strip: Σ_r λ_r / Σ_r φ_r (``strip_rows``). The column's water,
    Σ_r ρ_w φ_r V s, changes by the sum of the rows' fluxes, (κ k_c/μ) Σ_r λ_r ∂²s/∂x², where
    the rows share one s (k_c ≫ ρ_w g H)."""
    lam, phi = strip_rows(rows)
    return float(np.sum(lam) / np.sum(phi))


def strip_profiles(frames) -> np.ndarray:
    """[F, columns] the mean saturation of the strip's columns of one spacing, frame by frame."""
    kind, x, sat = (np.asarray(a) for a in (frames.kind, frames.x, frames.saturation))
    n_cols = int(round((END - POOL) / DX))
    out = np.zeros((kind.shape[0], n_cols))
    for k in range(kind.shape[0]):
        sand = kind[k] == SAND
        col = np.clip(np.floor((x[k][sand, 0] - POOL) / DX).astype(int), 0, n_cols - 1)
        out[k] = np.bincount(col, sat[k][sand], n_cols) / np.maximum(
            np.bincount(col, None, n_cols), 1
        )
    return out


def wetted_length(profile: np.ndarray, level: float) -> float:
    """Where the column saturations first fall below ``level``, from the strip's face, linearly
    between column centres [m]."""
    c = int(np.flatnonzero(profile < level)[0])
    if c == 0:
        return 0.0
    return (c - 0.5 + (profile[c - 1] - level) / (profile[c - 1] - profile[c])) * DX


class Imbibition:
    """A run's measurements: t [F] (s), the face saturation s0 [F] (the first column's), wetted
    length x_f [F] (m, where the profile falls to s0/2 of its frame: the pool's contact fills
    the face to s0 ≈ 0.85 over the first tenth of the run, and a fixed level would read that
    as a faster front), infiltration I [F] (kg of water in the strip per metre of depth), and
    over the last three quarters of the run the fitted exponents of x_f and I against t and D
    from the slope of x_f² against t."""

    def __init__(self, frames, dt: float):
        prof = strip_profiles(frames)
        self.t = (np.arange(prof.shape[0]) + 1) * SAVE * dt
        late = slice(prof.shape[0] // 4, None)
        self.s0 = prof[:, 0]
        self.x_f = np.array([wetted_length(p, 0.5 * p[0]) for p in prof])
        self.infiltration = np.sum(np.asarray(frames.absorbed), axis=1)
        lt = np.log(self.t[late])
        self.n_length = float(np.polyfit(lt, np.log(self.x_f[late]), 1)[0])
        self.n_infiltration = float(np.polyfit(lt, np.log(self.infiltration[late]), 1)[0])
        self.diffusivity = float(np.polyfit(self.t[late], self.x_f[late] ** 2, 1)[0]) / FRONT**2


def run_imbibition(kappa: float, chunks: int, scene=None):
    """(frames over ``chunks`` compiled rollouts of CHUNK steps, the scene): the same compiled
    function for every permeability (κ a traced Params leaf)."""
    scene = scene or load_scene(imbibition_scene())
    params = with_leaf(scene.params, "sand.permeability", kappa)
    state, nbrs, _ = ro.initialize_jit(scene.state, params, scene.cfg)
    frames = []
    for _ in range(chunks):
        state, nbrs, fr, diag = ro.rollout_jit(state, nbrs, params, scene.cfg, CHUNK, SAVE)
        check(diag, scene.cfg)
        frames.append(jax.tree.map(np.asarray, fr))
    return jax.tree.map(lambda *a: np.concatenate(a), *frames), scene


@pytest.fixture(scope="module")
def scene():
    return load_scene(imbibition_scene())


@pytest.fixture(scope="module")
def slow(scene):
    """κ/10 over 5 chunks (5.2 s): the front crosses 8 columns."""
    frames, _ = run_imbibition(KAPPA / 10, 5, scene)
    return Imbibition(frames, scene.cfg.dt)


@pytest.fixture(scope="module")
def fast(scene, slow):
    size = ro.rollout_jit._cache_size()
    frames, _ = run_imbibition(KAPPA, 1, scene)
    assert ro.rollout_jit._cache_size() == size  # a new κ compiles nothing
    return Imbibition(frames, scene.cfg.dt)


def test_the_wetted_length_and_the_infiltration_grow_as_sqrt_t(slow):
    """n = 0.50 ± 0.05 for the wetted length and for the cumulative infiltration."""
    print(f"slow: s0 {slow.s0[-1]:.3f} n_x {slow.n_length:.3f} n_I {slow.n_infiltration:.3f} "
          f"D {slow.diffusivity:.4g} x_f {slow.x_f[-1]:.4f}")  # fmt: skip
    assert slow.x_f[-1] > 6 * DX and slow.s0[-1] > 0.8
    assert abs(slow.n_length - 0.5) < 0.05, slow.n_length
    assert abs(slow.n_infiltration - 0.5) < 0.05, slow.n_infiltration


def test_the_front_speeds_up_with_permeability_as_the_diffusion_law_says(slow, fast):
    """D = κ k_c/(μ φ) x (the strip's Laplacian factor): within 15 % for κ and κ/10, and the ratio
    of the two fitted D within 15 % of 10 (the front ∝ √κ)."""
    law = strip_law() * K_C / MU
    print(f"fast: s0 {fast.s0[-1]:.3f} n_x {fast.n_length:.3f} n_I {fast.n_infiltration:.3f} "
          f"D {fast.diffusivity:.4g} law {law * KAPPA:.4g}")  # fmt: skip
    for run, kappa in ((slow, KAPPA / 10), (fast, KAPPA)):
        assert run.diffusivity == pytest.approx(law * kappa, rel=0.15), (run.diffusivity, kappa)
    assert fast.diffusivity / slow.diffusivity == pytest.approx(10.0, rel=0.15)
    half = fast.x_f[np.argmin(abs(fast.t - slow.t[-1] / 10))]
    assert half == pytest.approx(slow.x_f[-1], rel=0.15)  # the same κt, the same front


def test_the_laplacian_factor_is_one_inside_a_thick_bed():
    """Far from the faces of a bed the factor of the model's Laplacian is the continuum's (1),
    and the porosity φ0: the strip's factor is the free surface's doing."""
    lam, phi = strip_rows(rows=15)
    assert lam[7] == pytest.approx(1.0, rel=0.03) and phi[7] == pytest.approx(PHI0, abs=1e-6)
    assert strip_law() < 0.8 / PHI0


def test_the_wetting_depth_has_a_gradient_in_permeability_that_matches_its_secant(scene):
    """Acceptance (f), first part: d(depth)/d(ln κ) by reverse mode through 200 steps within 25 %
    of the secant over ±10 % of κ, and positive (more permeable, deeper); the depth is the fit's
    (``fitting.profiles.wetting_depth``, the centroid of the absorbed water)."""
    state, nbrs, _ = ro.initialize_jit(scene.state, scene.params, scene.cfg)

    def depth(log_kappa):
        params = with_leaf(scene.params, "sand.permeability", jnp.exp(log_kappa))
        final, _, _ = ro.advance(state, nbrs, params, scene.cfg, 200)
        return wetting_depth(final.x, final.kind, final.absorbed, POOL)

    value_and_grad = jax.jit(jax.value_and_grad(depth))  # one compilation for the three points
    log_k = jnp.log(jnp.float32(KAPPA))
    d0, grad = value_and_grad(log_k)
    step = float(np.log(1.1))
    ends = [float(value_and_grad(log_k + e)[0]) for e in (step, -step)]
    secant = (ends[0] - ends[1]) / (2 * step)
    print(f"depth {float(d0):.4g} m, gradient {float(grad):.4g}, secant {secant:.4g}")
    assert secant > 0 and float(grad) == pytest.approx(secant, rel=0.25)
