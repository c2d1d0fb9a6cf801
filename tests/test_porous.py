"""Porous flow (thesis 3.4–3.5): the pair exchange conserves water and keeps every saturation in
[0, 1] on both backends, light water particles are absorbed whole, over-full surface sand emits
into the free pool (and an empty pool is an error), and a scene with absorption and emission
conserves its water over 5,000 steps."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import box_config, fill_state, lattice

from jaxsand import load_scene
from jaxsand import rollout as ro
from jaxsand.core.context import Context
from jaxsand.core.errors import SimulationError, check
from jaxsand.core.params import NeighborConfig, PorousConfig, make_params
from jaxsand.core.state import FREE, SAND, WATER
from jaxsand.physics import pores, porous
from jaxsand.scene import SceneError
from jaxsand.sph import neighbors

DX = 0.01
SAND_PARAMS = dict(porosity=0.4, permeability=1e-9, capillary_pressure=2000.0)


def _mixed(seed: int, capacity_extra: int = 30, dry: bool = False):
    """A jittered 12 x 8 block, a third of it water, the sand at random saturations (dry: none),
    free slots after it. Returns (state, nbr, cfg on the JAX backend)."""
    rng = np.random.default_rng(seed)
    x = lattice((12, 8), DX, origin=DX, centred=True) + rng.normal(0, 0.05 * DX, (96, 2))
    kind = np.where(rng.uniform(size=96) < 0.33, WATER, SAND)
    rho0 = np.where(kind == SAND, 1600.0, 1000.0)
    cfg = box_config(
        2, (0.16, 0.12), 96 + capacity_extra, DX, 3 * DX, 2e-4,
        backend="jax", neighbors=NeighborConfig(capacity=48, cell_capacity=24),
        porous=PorousConfig(enabled=True),
    )  # fmt: skip
    s = fill_state(x, cfg.capacity, kind, rho0 * DX**2, 3 * DX)
    cap0 = 1000.0 * 0.4 * DX**2  # ρ_w φ0 V of a sand particle
    held = 0.0 if dry else rng.uniform(0.0, 1.0, 96) * cap0
    s = s._replace(absorbed=s.absorbed.at[:96].set(jnp.where(kind == SAND, held, 0.0)))
    nbr = neighbors.build(s.x, s.alive, cfg).nbr
    return s, nbr, cfg


def _stage(cfg):
    """The porous stage, jitted: (state, nbrs, params) -> (state, nbrs, report)."""

    def run(s, n, params):
        ctx, report = porous.porous_stage(Context(s, n, params, cfg))
        return ctx.state, ctx.nbrs, report

    return jax.jit(run)


def _exchange(cfg):
    """(state, nbr, params) -> (PorousFields, Exchange), jitted."""

    def run(s, nbr, params):
        fields = porous.porous_fields(s, nbr, params, cfg)
        return fields, porous.exchange(s, nbr, fields, params, cfg)

    return jax.jit(run)


def _water_total(s) -> float:
    return float(jnp.sum(jnp.where(s.kind == WATER, s.mass, 0.0)) + jnp.sum(s.absorbed))


@pytest.mark.parametrize("backend", ["jax", "numba"])
def test_the_exchange_conserves_water_and_keeps_saturation_in_bounds(backend):
    """One exchange, mild and then so strong (κ x 1e4) that the limits bind everywhere: the water
    lost equals the water gained, no pore fill leaves [0, max_fill] (nor saturation [0, 1]), no
    mass goes negative, and the compiled loops give the JAX loops' values."""
    s, nbr, cfg = _mixed(seed=1)
    cfg = cfg.replace(backend=backend)
    run = _exchange(cfg)
    for kappa in (1e-9, 1e-5):
        params = make_params(sand=dict(SAND_PARAMS, permeability=kappa))
        fields, ex = run(s, nbr, params)
        sand, water = s.kind == SAND, s.kind == WATER
        moved = float(jnp.sum(jnp.abs(ex.absorbed - s.absorbed)))
        assert moved > 1e-3 * float(jnp.sum(s.absorbed))
        np.testing.assert_allclose(_water_total(s._replace(absorbed=ex.absorbed, mass=ex.mass)),
                                   _water_total(s), rtol=2e-7)  # fmt: skip
        fill = pores.pore_fill(ex.absorbed, fields.capacity)
        assert float(jnp.min(jnp.where(sand, fill, 0.0))) >= -1e-6
        # full pores take more only as compressed pore water, up to PorousConfig.max_fill
        assert float(jnp.max(jnp.where(sand, fill, 0.0))) <= cfg.porous.max_fill + 1e-6
        assert float(jnp.max(pores.saturation(fill))) <= 1.0
        assert float(jnp.min(jnp.where(water, ex.mass, 1.0))) >= 0.0
        if backend == "numba":
            ref = _exchange(cfg.replace(backend="jax"))(s, nbr, params)[1]
            np.testing.assert_allclose(np.asarray(ex.absorbed), np.asarray(ref.absorbed),
                                       rtol=1e-5, atol=1e-9)  # fmt: skip


def test_dry_sand_draws_water_in_and_wet_sand_passes_it_down_the_potential():
    """Case B and A by sign: dry sand next to water gains, the water loses; absorbed water moves
    from the wetter to the drier of two sand particles (Ψ falls as s rises)."""
    s, nbr, cfg = _mixed(seed=2, dry=True)
    params = make_params(sand=SAND_PARAMS)
    _, ex = _exchange(cfg)(s, nbr, params)
    sand, water = np.asarray(s.kind == SAND), np.asarray(s.kind == WATER)
    assert np.all(np.asarray(ex.absorbed)[sand] >= 0) and np.sum(np.asarray(ex.absorbed)) > 0
    assert np.all(np.asarray(ex.mass)[water] <= np.asarray(s.mass)[water])
    # two sand particles alone, one wet: the dry one gains exactly what the wet one loses
    x = np.array([[0.05, 0.05], [0.05 + DX, 0.05]])
    two = fill_state(x, 4, SAND, 1600.0 * DX**2, 3 * DX)
    two = two._replace(absorbed=two.absorbed.at[0].set(0.3 * 1000.0 * 0.4 * DX**2))
    cfg2 = cfg.replace(capacity=4, neighbors={"capacity": 4})
    nbr2 = neighbors.build(two.x, two.alive, cfg2).nbr
    _, ex2 = _exchange(cfg2)(two, nbr2, params)
    gain = float(ex2.absorbed[1])
    assert gain > 0 and float(two.absorbed[0] - ex2.absorbed[0]) == pytest.approx(gain, rel=1e-6)


def test_a_water_particle_whose_mass_is_gone_is_released_into_the_sand():
    """Case B's end: a water particle below release_fraction of ρ_w Δx^d hands all its mass to
    its sand neighbor with the most room and its slot becomes free."""
    x = np.array([[0.05, 0.05], [0.05 + DX, 0.05], [0.05 - DX, 0.05]])
    cfg = box_config(2, 0.1, 5, DX, 3 * DX, 2e-4, backend="jax", porous=PorousConfig(True),
                     neighbors=NeighborConfig(capacity=8, cell_capacity=8))  # fmt: skip
    s = fill_state(x, 5, [WATER, SAND, SAND], [0.01 * 1000 * DX**2, 0.16, 0.16], 3 * DX)
    s = s._replace(absorbed=s.absorbed.at[1].set(0.02))  # particle 2 has more room
    nbr = neighbors.build(s.x, s.alive, cfg).nbr
    params = make_params(sand=SAND_PARAMS)
    fields, _ = _exchange(cfg)(s, nbr, params)
    hand_over = jax.jit(lambda s, n, c: porous.hand_over(s, n, c, params, cfg))
    out, released, handed = hand_over(s, nbr, fields.capacity)
    assert int(released) == 1 and int(out.kind[0]) == FREE and float(out.mass[0]) == 0.0
    assert float(out.absorbed[2]) == pytest.approx(float(s.mass[0]), rel=1e-6)
    assert float(out.absorbed[1]) == float(s.absorbed[1]) and float(handed) > 0


def _overfull_column(capacity: int):
    """A 4 x 3 sand block whose top middle particle holds twice its pore volume, no water."""
    x = lattice((4, 3), DX, origin=0.0, centred=True) + np.array([0.02, 0.0])
    cfg = box_config(2, (0.08, 0.08), capacity, DX, 3 * DX, 2e-4, backend="jax",
                     porous=PorousConfig(True), neighbors=NeighborConfig(16, 16))  # fmt: skip
    s = fill_state(x, capacity, SAND, 1600.0 * DX**2, 3 * DX)
    top = 5  # column 1, row 2 (the last axis runs fastest)
    s = s._replace(absorbed=s.absorbed.at[top].set(2.0 * 1000.0 * 0.4 * DX**2))
    return s, cfg, top


def test_overfull_surface_sand_emits_a_water_particle_from_the_pool():
    """Case C with no water near: the excess over the pore volume leaves as a new water particle
    above the sand, water mass conserved, and the next step rebuilds the neighbor list."""
    s, cfg, top = _overfull_column(16)
    params = make_params(sand=SAND_PARAMS)
    nbrs, _ = neighbors.refresh(s, neighbors.empty_list(16, 2, 16), cfg, force=True)
    out, out_nbrs, report = _stage(cfg)(s, nbrs, params)
    new = np.flatnonzero(np.asarray(out.kind) == WATER)
    assert int(report.emitted) == 1 and len(new) == 1 and int(report.flags) == 0
    assert float(out.x[new[0], 1]) > float(s.x[top, 1])  # on the surface side
    np.testing.assert_allclose(_water_total(out), _water_total(s), rtol=1e-6)
    assert float(jnp.max(out.saturation)) <= 1.0
    assert bool(neighbors.moved_past_skin(out.x, out_nbrs.x_ref, out.alive, cfg))


def test_emission_that_finds_the_pool_empty_is_an_error_and_overwrites_nothing():
    s, cfg, top = _overfull_column(12)  # every slot taken
    params = make_params(sand=SAND_PARAMS)
    nbrs, _ = neighbors.refresh(s, neighbors.empty_list(12, 2, 16), cfg, force=True)
    out, _, report = _stage(cfg)(s, nbrs, params)
    assert int(report.pool_short) == 1 and int(report.emitted) == 0
    np.testing.assert_array_equal(np.asarray(out.kind), np.asarray(s.kind))
    np.testing.assert_array_equal(np.asarray(out.x), np.asarray(s.x))
    np.testing.assert_allclose(_water_total(out), _water_total(s), rtol=1e-6)
    with pytest.raises(SimulationError, match=r"free pool empty.*raise \[domain\] capacity"):
        check({"porous": report}, cfg)


MIXED_SCENE = {
    "domain": {"dim": 2, "lower": [0.0, 0.0], "upper": [0.3, 0.15], "spacing": 0.01},
    "time": {"duration": 1.0, "frame_every": 0.2},
    "sand": {
        "porosity": 0.4,
        "permeability": 2e-9,
        "capillary_pressure": 300.0,
        "cohesion": 400.0,
    },  # fmt: skip
    "neighbors": {"backend": "jax"},
    "body": [
        {
            "material": "sand",
            "shape": "box",
            "lower": [0.0, 0.0],
            "upper": [0.08, 0.1],
            "saturation": 1.0,
        },  # fmt: skip
        {"material": "water", "shape": "box", "lower": [0.08, 0.0], "upper": [0.2, 0.03]},
        {"material": "sand", "shape": "box", "lower": [0.2, 0.0], "upper": [0.3, 0.06]},
    ],
}


def test_water_mass_is_conserved_over_5000_steps_with_absorption_and_emission():
    """Acceptance (a): a soaked sand block drains into a pool (case C: its potential ρ_w g z
    stands above the pool's, and its capillary fringe k_c/(ρ_w g) = 3 cm is lower than the
    block) while a dry block beside it drinks from the pool (case B). Free + absorbed water is
    conserved to 1e-5 relative, sand mass exactly, and every frame's saturations lie in [0, 1];
    the frames carry absorbed and saturation."""
    sc = load_scene(MIXED_SCENE)
    assert sc.cfg.porous.enabled
    state, nbrs, _ = ro.initialize_jit(sc.state, sc.params, sc.cfg)
    sand_mass = float(jnp.sum(jnp.where(state.kind == SAND, state.mass, 0.0)))
    final, _, frames, diags = ro.rollout_jit(
        state, nbrs, sc.params, sc.cfg, n_steps=5000, save_every=1000
    )
    check(diags, sc.cfg)
    rep = diags["porous"]
    assert float(jnp.sum(rep.drawn_in)) > 0.05 and float(jnp.sum(rep.given_out)) > 0.02
    rel = abs(_water_total(final) - _water_total(state)) / _water_total(state)
    print(f"water conserved to {rel:.2g}; largest pore fill {float(jnp.max(rep.max_fill)):.4f}")
    assert rel < 1e-5, rel
    assert float(jnp.sum(jnp.where(final.kind == SAND, final.mass, 0.0))) == sand_mass
    sat = np.asarray(frames.saturation)
    assert sat.min() >= 0.0 and sat.max() <= 1.0
    sand = np.asarray(frames.kind) == SAND
    dry = sand & (np.asarray(frames.x)[..., 0] > 0.2)
    assert np.asarray(frames.absorbed)[-1][dry[-1]].sum() > 0.05  # the dry block took water
    assert not np.any(np.isnan(np.asarray(final.x)))


@pytest.mark.parametrize(
    "change,match",
    [
        ({"sand": {"porosity": 1.2}}, r"\[sand\] porosity must be in \[0, 1\)"),
        ({"sand": {"porosity": 0.4, "permeability": 0.0}}, r"\[sand\] permeability must be > 0"),
        ({"sand": {"porosity": 0.4, "peak_saturation": 1.5}}, r"peak_saturation must be in"),
        ({"sand": {"permeability": 1e-10}}, r"permeability needs porous sand"),
        ({"sand": {"porosity": 0.4, "capillary_pressure": "high"}}, r"must be a number"),
        ({"body": 1, "saturation": 0.5}, r"saturation is a key of sand bodies only"),
        ({"body": 2, "saturation": 1.5}, r"saturation must be in \[0, 1\]"),
        ({"body": 2, "saturation": 0.5}, r"saturation needs porous sand"),
    ],
)
def test_a_bad_porous_key_or_value_is_a_clear_error(tiny_dict, change, match):
    if "body" in change:
        tiny_dict["body"][change["body"] - 1]["saturation"] = change["saturation"]
    else:
        tiny_dict.setdefault("sand", {}).update(change["sand"])
    with pytest.raises(SceneError, match=match):
        load_scene(tiny_dict)


def test_porous_keys_set_params_and_a_body_its_saturation(tiny_dict):
    """The [sand] porous keys reach SandParams (permeability a traced leaf by path), a sand body's
    saturation its absorbed water at φ0; without porosity the stage is left out."""
    from jaxsand.core.params import leaf, with_leaf

    assert not load_scene(tiny_dict).cfg.porous.enabled
    tiny_dict["sand"] = {"porosity": 0.35, "permeability": 3e-11, "capillary_cohesion": 150.0}
    tiny_dict["body"][1]["saturation"] = 0.5
    sc = load_scene(tiny_dict)
    assert sc.cfg.porous.enabled
    assert float(leaf(sc.params, "sand.permeability")) == pytest.approx(3e-11)
    assert float(sc.params.sand.capillary_cohesion) == 150.0
    p2 = with_leaf(sc.params, "sand.permeability", 1e-10)
    assert float(p2.sand.permeability) == pytest.approx(1e-10)
    sand = np.asarray(sc.state.kind) == SAND
    vol = np.asarray(sc.state.mass)[sand] / 1600.0
    np.testing.assert_allclose(np.asarray(sc.state.absorbed)[sand], 0.5 * 1000 * 0.35 * vol,
                               rtol=1e-6)  # fmt: skip
    assert np.all(np.asarray(sc.state.saturation)[sand] == 0.5)


def test_the_stage_is_left_out_without_porous_sand(tiny_dict):
    sc = load_scene(tiny_dict)
    state, nbrs, _ = ro.initialize_jit(sc.state, sc.params, sc.cfg)
    _, _, diag = jax.jit(lambda s, n: ro.advance(s, n, sc.params, sc.cfg, 2))(state, nbrs)
    assert "porous" not in diag


def test_a_run_writes_the_absorbed_water_into_its_frames_and_summary(tiny_dict, tmp_path):
    """The output contract: frames carry absorbed and saturation of the sand, the summary the
    porous report."""
    import json

    from jaxsand import simulate

    tiny_dict["sand"] = {"porosity": 0.4, "permeability": 1e-9}
    tiny_dict["body"][1]["saturation"] = 0.3
    tiny_dict["output"] = {"formats": ["npz"], "preview": False}
    tiny_dict["neighbors"] = {"backend": "jax"}
    simulate(load_scene(tiny_dict), tmp_path / "out", progress=False)
    last = np.load(sorted((tmp_path / "out" / "frames").glob("frame_*.npz"))[-1])
    sand = last["kind"] == SAND
    assert np.all(last["absorbed"][sand] > 0) and np.all(last["absorbed"][~sand] == 0)
    assert np.all((last["saturation"][sand] > 0) & (last["saturation"][sand] <= 1))
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    porous_summary = summary["diagnostics"]["porous"]
    assert porous_summary["max_saturation"] <= 1.0 and porous_summary["absorbed"] > 0


def test_a_3d_scene_on_the_compiled_loops_absorbs_and_conserves_water():
    """The stage in 3D (gravity along −z) and on the "numba" backend end to end: a pool beside a
    damp bed, 300 steps: water drawn in, conserved to 1e-6, saturation in [0, 1]."""
    scene = {
        "domain": {
            "dim": 3,
            "lower": [0.0, 0.0, 0.0],
            "upper": [0.16, 0.08, 0.1],
            "spacing": 0.01,
        },  # fmt: skip
        "time": {"duration": 0.1, "frame_every": 0.01},
        "sand": {"porosity": 0.4, "permeability": 1e-9, "cohesion": 300.0},
        "neighbors": {"backend": "numba"},
        "body": [
            {
                "material": "water",
                "shape": "box",
                "lower": [0.0, 0.0, 0.0],
                "upper": [0.06, 0.08, 0.04],
            },  # fmt: skip
            {
                "material": "sand",
                "shape": "box",
                "lower": [0.06, 0.0, 0.0],
                "upper": [0.16, 0.08, 0.05],
                "saturation": 0.2,
            },  # fmt: skip
        ],
    }
    sc = load_scene(scene)
    state, nbrs, _ = ro.initialize_jit(sc.state, sc.params, sc.cfg)
    final, _, diag = ro.advance_jit(state, nbrs, sc.params, sc.cfg, 300)
    check(diag, sc.cfg)
    assert float(diag["porous"].drawn_in) > 0.01
    rel = abs(_water_total(final) - _water_total(state)) / _water_total(state)
    assert rel < 1e-6, rel
    sat = np.asarray(final.saturation)
    assert sat.min() >= 0.0 and sat.max() <= 1.0 and not np.any(np.isnan(np.asarray(final.x)))
