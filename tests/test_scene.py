"""Scene files: validation errors name the key; sampling, mass calibration and sizing."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

import jaxsand
from jaxsand import scene as scene_mod
from jaxsand.core.errors import raised
from jaxsand.core.params import make_params
from jaxsand.physics import water
from jaxsand.rollout import initialize_jit
from jaxsand.scene import DEFAULT_SCENE, SceneError, load_scene
from jaxsand.sph.timestep import stable_dt


def _set(path: str, value):
    """A mutation of a scene dict: set the key at a dotted path ('body.0.shape'), or delete it
    when value is DELETE."""

    def apply(d):
        *parents, last = path.split(".")
        for p in parents:
            d = d[int(p)] if p.isdigit() else d[p]
        if value is DELETE:
            del d[int(last) if last.isdigit() else last]
        else:
            d[int(last) if last.isdigit() else last] = value

    return apply


DELETE = object()

MALFORMED = [
    ("unknown section", _set("fluid", {}), "unknown section 'fluid'; allowed: [domain]"),
    ("unknown key", _set("domain.spacng", 0.01), "[domain] has unknown key 'spacng'; allowed keys"),
    ("wrong type", _set("domain.spacing", "0.01"), "[domain] spacing must be a number, got '0.01'"),
    ("bool as int", _set("domain.dim", True), "[domain] dim must be an integer"),
    ("negative spacing", _set("domain.spacing", -0.01), "[domain] spacing must be > 0, got -0.01"),
    ("missing spacing", _set("domain.spacing", DELETE), "[domain] spacing is required"),
    ("zero duration", _set("time.duration", 0.0), "[time] duration must be > 0, got 0.0"),
    ("dim 4", _set("domain.dim", 4), "[domain] dim must be 2 or 3, got 4"),
    ("lower >= upper", _set("domain.upper", [0.6, 0.0]), "[domain] lower must be < upper"),
    ("vector length", _set("domain.upper", [0.6, 0.4, 0.4]), "[domain] upper must be a list of 2"),
    (
        "body outside",
        _set("body.0.upper", [0.7, 0.2]),
        "[[body]] 1 (box) reaches outside the domain",
    ),
    (
        "unknown shape",
        _set("body.0.shape", "cone"),
        "[[body]] 1 shape must be one of 'box', 'sphere'",
    ),
    ("unknown material", _set("body.1.material", "mud"), "[[body]] 2 (cylinder) material must be"),
    (
        "key of another shape",
        _set("body.0.radius", 0.1),
        "[[body]] 1 (box) has unknown key 'radius'",
    ),
    ("no particles", _set("body.1.radius", 0.001), "[[body]] 2 (cylinder) holds no particles"),
    ("capacity too small", _set("domain.capacity", 10), "[domain] capacity (10) is smaller than"),
    ("dt unstable", _set("time.dt", 0.01), "[time] dt (0.01 s) is above the largest stable dt"),
    (
        "frame_every > duration",
        _set("time.frame_every", 1.0),
        "[time] frame_every (1 s) must be <=",
    ),
    ("no bodies", _set("body", DELETE), "no bodies: add at least one [[body]]"),
    (
        "friction angle",
        _set("sand", {"friction_angle": 95}),
        "[sand] friction_angle must be in (0, 90)",
    ),
    (
        "negative cohesion",
        _set("sand", {"cohesion": -1.0}),
        "[sand] cohesion must be >= 0, got -1.0",
    ),
    (
        "output format",
        _set("output", {"formats": ["ply"]}),
        "[output] formats must be a list drawn",
    ),
    ("preview type", _set("output", {"preview": "yes"}), "[output] preview must be true or false"),
    (
        "checkpoint_every",
        _set("output", {"checkpoint_every": 0}),
        "[output] checkpoint_every must be > 0, got 0",
    ),
    ("neighbor capacity", _set("neighbors", {"capacity": 0}), "[neighbors] capacity must be > 0"),
    (
        "wall capacity",
        _set("neighbors", {"wall_capacity": -5}),
        "[neighbors] wall_capacity must be > 0",
    ),
    (
        "backend",
        _set("neighbors", {"backend": "native"}),
        "[neighbors] backend must be one of 'numba', 'jax', got 'native'",
    ),
    (
        "pair sum",
        _set("neighbors", {"pair_sum": "numba"}),
        "[neighbors] pair_sum must be one of 'scan', 'dense', got 'numba'",
    ),
    ("negative damping", _set("time.damping", -1.0), "[time] damping must be >= 0, got -1.0"),
    ("damping type", _set("time.damping", "0.1"), "[time] damping must be a number, got '0.1'"),
    (
        "smooth_yield type",
        _set("sand", {"smooth_yield": 1}),
        "[sand] smooth_yield must be true or false, got 1",
    ),
    (
        "wall friction",
        _set("sand", {"wall_friction": "all"}),
        "[sand] wall_friction must be one of 'contact', 'load', got 'all'",
    ),
    (
        "wall friction of the clusters model",
        _set("sand", {"model": "clusters", "wall_friction": "load"}),
        "[sand] wall_friction ('load') applies to model = \"elastoplastic\" only; "
        "leave it out with model = 'clusters'",
    ),
    (
        "zero yield_temperature",
        _set("sand", {"yield_temperature": 0.0}),
        "[sand] yield_temperature must be > 0, got 0.0",
    ),
    (
        "yield_temperature type",
        _set("sand", {"yield_temperature": True}),
        "[sand] yield_temperature must be a number, got True",
    ),
]


@pytest.mark.parametrize(
    "mutate, fragment", [m[1:] for m in MALFORMED], ids=[m[0] for m in MALFORMED]
)
def test_malformed_scene_names_the_key(tiny_dict, mutate, fragment):
    mutate(tiny_dict)
    with pytest.raises(SceneError) as info:
        load_scene(tiny_dict)
    assert fragment in str(info.value)


def test_error_fragments_are_distinct():
    fragments = [m[2] for m in MALFORMED]
    assert len(set(fragments)) == len(fragments) >= 12


def test_unreadable_file(tmp_path):
    with pytest.raises(SceneError, match="cannot read scene file"):
        load_scene(tmp_path / "missing.toml")


def test_toml_syntax_error(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[domain]\ndim = \n")
    with pytest.raises(SceneError, match="is not valid TOML"):
        load_scene(path)


def test_scene_error_is_value_error():
    assert issubclass(SceneError, ValueError)


def test_toml_and_dict_agree(tiny_toml, tiny_dict):
    a, b = load_scene(tiny_toml), load_scene(tiny_dict)
    assert a.cfg == b.cfg and a.name == b.name == "tiny"
    np.testing.assert_array_equal(np.asarray(a.state.x), np.asarray(b.state.x))


def _alive(scene):
    kind = np.asarray(scene.state.kind)
    return np.asarray(scene.state.x)[kind > 0], kind[kind > 0]


@pytest.mark.parametrize("dim", [2, 3])
def test_box_count_equals_lattice_count(dim):
    spacing = 0.05
    lo, hi = [0.1, 0.05, 0.0][:dim], [0.4, 0.35, 0.2][:dim]
    s = load_scene(
        {
            "domain": {"dim": dim, "lower": [0.0] * dim, "upper": [0.5] * dim, "spacing": spacing},
            "time": {"duration": 0.01, "frame_every": 0.01},
            "body": [{"material": "water", "shape": "box", "lower": lo, "upper": hi}],
        }
    )
    x, _ = _alive(s)
    expected = math.prod(round((h - l) / spacing) for l, h in zip(lo, hi, strict=True))
    assert x.shape == (expected, dim)
    assert np.all(x >= np.array(lo)) and np.all(x <= np.array(hi))


def test_bodies_do_not_overlap():
    s = load_scene(
        {
            "domain": {"dim": 2, "lower": [0.0, 0.0], "upper": [1.0, 1.0], "spacing": 0.05},
            "time": {"duration": 0.01, "frame_every": 0.01},
            "body": [
                {"material": "water", "shape": "box", "lower": [0.0, 0.0], "upper": [0.5, 0.5]},
                {"material": "sand", "shape": "box", "lower": [0.25, 0.25], "upper": [0.75, 0.75]},
            ],
        }
    )
    x, kind = _alive(s)
    assert len(np.unique(np.round(x / 0.05, 3), axis=0)) == len(x)
    assert np.sum(kind == 1) == 100  # the first body keeps the shared points
    assert np.sum(kind == 2) == 100 - 25


def test_sphere_and_cylinder_sampling():
    s = load_scene(
        {
            "domain": {"dim": 3, "lower": [0.0] * 3, "upper": [1.0] * 3, "spacing": 0.1},
            "time": {"duration": 0.01, "frame_every": 0.01},
            "body": [
                {"material": "water", "shape": "sphere", "center": [0.5, 0.5, 0.7], "radius": 0.25},
                {
                    "material": "sand",
                    "shape": "cylinder",
                    "center": [0.5, 0.5, 0.0],
                    "radius": 0.3,
                    "height": 0.4,
                },
            ],
        }
    )
    x, kind = _alive(s)
    sphere = np.linalg.norm(x[kind == 1] - [0.5, 0.5, 0.7], axis=-1)
    cyl = x[kind == 2]
    assert np.all(sphere <= 0.25 + 1e-6)
    assert np.all(np.linalg.norm(cyl[:, :2] - 0.5, axis=-1) <= 0.3 + 1e-6)
    assert np.all((cyl[:, 2] >= 0.0) & (cyl[:, 2] <= 0.4))
    # brute force over the whole lattice
    c = (np.arange(10) + 0.5) * 0.1
    grid = np.stack(np.meshgrid(c, c, c, indexing="ij"), -1).reshape(-1, 3)
    in_sphere = np.linalg.norm(grid - [0.5, 0.5, 0.7], axis=-1) <= 0.25 + 1e-9
    assert np.sum(kind == 1) == np.sum(in_sphere)


def test_cylinder_in_2d_is_a_box(tiny_dict):
    tiny_dict["body"] = [tiny_dict["body"][1]]
    cyl = _alive(load_scene(tiny_dict))[0]
    tiny_dict["body"] = [
        {"material": "sand", "shape": "box", "lower": [0.35, 0.0], "upper": [0.45, 0.1]}
    ]
    box = _alive(load_scene(tiny_dict))[0]
    np.testing.assert_array_equal(cyl, box)


@pytest.mark.parametrize("dim, material", [(2, "water"), (2, "sand"), (3, "water")])
def test_mass_calibration_gives_rest_density(dim, material):
    spacing, n = 0.02, 12
    side = n * spacing
    s = load_scene(
        {
            "domain": {
                "dim": dim,
                "lower": [0.0] * dim,
                "upper": [side + 0.1] * dim,
                "spacing": spacing,
            },
            "time": {"duration": 0.01, "frame_every": 0.01},
            "body": [
                {
                    "material": material,
                    "shape": "box",
                    "lower": [0.05] * dim,
                    "upper": [0.05 + side] * dim,
                }
            ],
        }
    )
    state, nbrs, diag = initialize_jit(s.state, s.params, s.cfg)
    assert raised(diag) == 0
    # the summation density (6) itself: a step of elastoplastic sand alone does not read it
    summed = water.density(state, nbrs.nbr, water.wall_images(state, s.cfg), s.params, s.cfg)
    kind = np.asarray(state.kind)
    x, rho = np.asarray(state.x)[kind > 0], np.asarray(summed)[kind > 0]
    h = s.cfg.support
    interior = np.all((x > 0.05 + h) & (x < 0.05 + side - h), axis=-1)
    assert interior.sum() >= 16
    rho0 = 1000.0 if material == "water" else 1600.0
    np.testing.assert_allclose(rho[interior], rho0, rtol=5e-3)


def test_defaults_and_sizing(tiny_dict):
    s = load_scene(tiny_dict)
    cfg, n = s.cfg, int(np.sum(np.asarray(s.state.kind) > 0))
    assert n == 100 + 30
    assert cfg.capacity % 64 == 0 and cfg.capacity >= 1.25 * n
    assert cfg.support == pytest.approx(3.0 * 0.02) and cfg.neighbors.skin == pytest.approx(
        0.3 * 0.02
    )
    np.testing.assert_allclose(np.asarray(s.state.h)[:n], cfg.support, rtol=1e-6)
    assert cfg.neighbors.capacity == math.ceil(1.3 * math.pi * cfg.search_radius**2 / 0.02**2)
    assert s.steps_per_frame * cfg.dt == pytest.approx(s.frame_every, rel=1e-12)
    assert s.n_frames == 3
    v_max = math.sqrt(2 * 9.81 * 0.19)
    assert float(s.params.sound_speed) == pytest.approx(10 * v_max, rel=1e-6)
    assert cfg.dt <= stable_dt(0.02, 10 * v_max, v_max, 1e-3, 1000.0)
    assert float(s.params.sand.friction_angle) == pytest.approx(math.radians(30.0))
    assert float(s.params.gravity) == pytest.approx(9.81)
    assert s.output == {
        "formats": ["npz", "vtk", "surface"],
        "preview": True,
        "checkpoint_every": 10,
    }
    kind = np.asarray(s.state.kind)
    assert set(np.unique(kind[:n])) == {1, 2} and np.all(kind[n:] == 0)


def test_given_values_are_used(tiny_dict):
    tiny_dict["domain"].update(capacity=200, support=2.5)
    tiny_dict["time"]["dt"] = 1e-4
    tiny_dict["water"] = {"speed_of_sound": 40.0, "viscosity": 0.0}
    tiny_dict["sand"] = {"friction_angle": 35.0, "cohesion": 50.0}
    tiny_dict["neighbors"] = {"capacity": 40, "cell_capacity": 30, "skin": 0.5}
    tiny_dict["body"][0]["velocity"] = [1.0, 0.0]
    s = load_scene(tiny_dict)
    assert (
        s.cfg.capacity == 200
        and s.cfg.neighbors.capacity == 40
        and s.cfg.neighbors.cell_capacity == 30
    )
    assert s.cfg.support == pytest.approx(0.05) and s.cfg.neighbors.skin == pytest.approx(0.01)
    assert s.cfg.dt == pytest.approx(1e-4) and s.steps_per_frame == 200
    assert float(s.params.sound_speed) == 40.0
    assert float(s.params.sand.cohesion) == 50.0
    assert float(s.params.sand.friction_angle) == pytest.approx(math.radians(35.0))
    v = np.asarray(s.state.v)[np.asarray(s.state.kind) == 1]
    np.testing.assert_allclose(v, [[1.0, 0.0]] * len(v))


def test_damping_and_yield_keys_reach_params_and_config(tiny_dict):
    s = load_scene(tiny_dict)
    default = make_params()
    assert float(s.params.damping) == 0.0 and s.cfg.sand.smooth_yield is False
    assert float(s.params.sand.yield_temperature) == float(default.sand.yield_temperature)
    tiny_dict["time"]["damping"] = 40.0
    tiny_dict["sand"] = {"smooth_yield": True, "yield_temperature": 250.0}
    s = load_scene(tiny_dict)
    assert float(s.params.damping) == 40.0
    assert s.cfg.sand.smooth_yield is True
    assert float(s.params.sand.yield_temperature) == 250.0
    tiny_dict["time"]["damping"] = 0  # an integer is a number too
    assert float(load_scene(tiny_dict).params.damping) == 0.0


def test_lattice_density_is_the_kernel_sum():
    total = scene_mod.lattice_density(0.1, 0.3, 2)
    k = np.arange(-3, 4)
    r = 0.1 * np.hypot(*np.meshgrid(k, k))
    q = r / 0.3
    w = 7 / np.pi / 0.3**2 * np.clip(1 - q, 0, None) ** 4 * (1 + 4 * q)
    assert total == pytest.approx(w.sum(), rel=1e-5)


def test_embedded_default_scene_loads():
    s = load_scene(DEFAULT_SCENE)
    assert s.cfg.dim == 3 and s.name == "sand_castle_wave"
    kind = np.asarray(s.state.kind)
    assert np.sum(kind == 1) > 0 and np.sum(kind == 2) > 0  # the wave and the castle


@pytest.mark.parametrize(
    "name",
    [
        "dam_break_2d",
        "dam_break_3d",
        "hydrostatic_tank_2d",
        "sand_bunny",
        "sand_duck_water",
        "sand_castle_3d",
        "dam_break_sand_bed_2d",
        "sand_on_ramp_2d",
        "sand_column_collapse_2d",
        "sand_column_fit_2d",
        "damp_wall_in_water_2d",
    ],
)
def test_examples_load(name):
    s = load_scene(Path(__file__).parents[1] / "examples" / f"{name}.toml")
    assert s.name == name and int(np.sum(np.asarray(s.state.kind) > 0)) > 0


def test_public_api():
    for name in (
        "load_scene",
        "simulate",
        "Params",
        "Config",
        "State",
        "SceneError",
        "SimulationError",
    ):
        assert hasattr(jaxsand, name)
    assert callable(jaxsand.pipeline.step) and callable(jaxsand.rollout.rollout)


def test_readme_scene_block_loads():
    readme = (Path(__file__).parents[1] / "README.md").read_text()
    block = re.search(r"```toml\n(.*?)```", readme, re.S).group(1)
    s = load_scene(scene_mod.tomllib.loads(block))
    assert s.name == "dam_break_2d" and s.cfg.dim == 2
