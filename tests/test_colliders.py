"""Static colliders ([[collider]]): the signed distance field, the contact, Coulomb friction of
sand on them, and their bad inputs.

Physics is checked against what a rigid plane does, independently of the code: a particle that
lands on it stops at the contact distance; water slides down a plane tilted by θ at g sin θ; a
block of sand rests on it when tan θ < tan φ and slides at g (sin θ − tan φ cos θ) when not.
The planes are the top faces of slabs given as mesh files, tilted by the scene's rotate; their
distance is computed here from the slab's placement, not read from the field.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsand
from jaxsand.boundary.colliders import collider_distance
from jaxsand.core.errors import SimulationError
from jaxsand.scene import SceneError, load_scene
from jaxsand.scene.colliders import parse_colliders

pytestmark = pytest.mark.xdist_group("colliders")  # its module fixtures run once, on one worker

G = 9.81
PHI = 30.0  # friction angle of the sand [degrees]
DX = 0.01  # spacing [m]
CONTACT = 0.5 * DX  # the contact distance the colliders keep (scene.colliders.CONTACT)
SLAB = (1.0, 0.1, 0.4)  # extents of the slab mesh [m]
CENTRE_2D = np.array([0.3, 0.15])


@pytest.fixture(scope="module")
def slab(tmp_path_factory):
    """Path of an STL slab centred on the origin, SLAB extents."""
    import trimesh

    path = tmp_path_factory.mktemp("meshes") / "slab.stl"
    trimesh.creation.box(extents=SLAB).export(str(path))
    return path


def along_and_height(x: np.ndarray, tilt: float, centre: np.ndarray):
    """(s, d): the coordinate of points x [n, 2] along the slab's top face (up the slope) and
    their height above that face, for the slab rotated by ``tilt`` degrees about z."""
    th = math.radians(tilt)
    up = np.array([math.cos(th), math.sin(th)])
    normal = np.array([-math.sin(th), math.cos(th)])
    return (x - centre) @ up, (x - centre) @ normal - SLAB[1] / 2


def scene_2d(slab, tilt: float, bodies: list) -> dict:
    """A 2D scene of the bodies above the slab rotated by ``tilt`` degrees about z; the sizes
    that Config depends on are fixed so that scenes of one tilt share their compilation."""
    return {
        "domain": {
            "dim": 2,
            "lower": [0.0, 0.0],
            "upper": [0.6, 0.4],
            "spacing": DX,
            "capacity": 64,
        },
        "time": {"duration": 0.4, "frame_every": 0.02, "dt": 1.25e-4},
        "water": {"speed_of_sound": 25.0},
        "sand": {"friction_angle": PHI, "cohesion": 200.0},
        "neighbors": {"wall_capacity": 64},
        "body": bodies,
        "collider": [
            {
                "shape": "mesh",
                "file": str(slab),
                "rotate": [0.0, 0.0, tilt],
                "translate": [*CENTRE_2D, 0.0],
            }
        ],
        "output": {"preview": False},
    }


def one(material: str, x, y) -> dict:
    """A body of one particle at the lattice point nearest (x, y)."""
    return {"material": material, "shape": "box", "lower": [x, y], "upper": [x + DX, y + DX]}


@pytest.fixture(scope="module")
def dropped_out(tmp_path_factory):
    return tmp_path_factory.mktemp("dropped")


@pytest.fixture(scope="module")
def dropped(slab, dropped_out):
    """A sand particle and a water particle dropped onto the slab tilted by 25° (< φ): the
    result of the run, written to ``dropped_out`` with its preview."""
    bodies = [one("sand", 0.50, 0.36), one("water", 0.35, 0.33)]  # water slides away from sand
    scene = scene_2d(slab, 25.0, bodies)
    scene["output"] = {"formats": ["npz"], "preview": True}
    return jaxsand.simulate(load_scene(scene), out_dir=dropped_out, progress=False)


def test_particle_falling_onto_a_mesh_collider_stops_on_it(dropped):
    x = np.stack([f["x"][f["kind"] == 2][0] for f in dropped.frames])  # the sand particle
    v = np.stack([f["v"][f["kind"] == 2][0] for f in dropped.frames])
    _, height = along_and_height(x, 25.0, CENTRE_2D)
    assert height[0] > 0.05  # it starts well above and falls ...
    landed = height < CONTACT + 0.1 * DX
    assert landed[-10:].all()
    # ... never goes deeper than 0.1 spacing into the contact layer, and stays put (tan 25° < μ)
    assert np.min(height) > CONTACT - 0.1 * DX, np.min(height) / DX
    assert np.max(np.abs(height[landed] - CONTACT)) < 0.1 * DX
    assert np.max(np.linalg.norm(v[-5:], axis=-1)) < 1e-2
    assert np.ptp(x[-10:], axis=0).max() < 0.05 * DX
    assert dropped.summary["diagnostics"]["max_collider_depth"] < DX


def test_water_slides_freely_down_a_mesh_collider(dropped):
    frames = dropped.frames
    t = np.array([float(f["t"]) for f in frames])
    x = np.stack([f["x"][f["kind"] == 1][0] for f in frames])
    s, height = along_and_height(x, 25.0, CENTRE_2D)
    on = (height < CONTACT + 0.1 * DX) & (x[:, 0] > 0.05)  # on the slope, before the wall
    assert on.sum() >= 8
    assert np.all(height[on] > CONTACT - 0.1 * DX)
    accel = 2.0 * np.polyfit(t[on], s[on], 2)[0]
    assert accel == pytest.approx(-G * math.sin(math.radians(25.0)), rel=0.03)


@pytest.mark.parametrize("tilt", [PHI - 5.0, PHI + 5.0])
def test_sand_block_rests_below_phi_and_slides_above(slab, tilt):
    """A cohesive block (it keeps its shape) on the slab: the base friction is Coulomb's with
    μ = tan φ, so its centre of mass stays below φ and accelerates at g (sin θ − μ cos θ)
    above it."""
    block = {"material": "sand", "shape": "box", "lower": [0.25, 0.2], "upper": [0.35, 0.24]}
    run = jaxsand.simulate(load_scene(scene_2d(slab, tilt, [block])), out_dir=None)
    t = np.array([float(f["t"]) for f in run.frames])
    centre = np.stack([f["x"].mean(axis=0) for f in run.frames])
    s, _ = along_and_height(centre[None], tilt, CENTRE_2D)
    s = s[0]
    late = t >= 0.2 - 1e-9  # after the block settled onto the slope
    heights = [along_and_height(f["x"], tilt, CENTRE_2D)[1] for f in run.frames]
    assert min(h.min() for h in heights) > CONTACT - 0.1 * DX
    th, mu = math.radians(tilt), math.tan(math.radians(PHI))
    if tilt < PHI:
        assert abs(s[late][-1] - s[late][0]) < 0.1 * DX
    else:
        expected = G * (math.sin(th) - mu * math.cos(th))
        accel = -2.0 * np.polyfit(t[late], s[late], 2)[0]
        assert accel == pytest.approx(expected, rel=0.2)
        assert s[late][0] - s[late][-1] > 3 * DX


def test_3d_particles_on_a_tilted_mesh_collider(slab):
    """3D: the slab (turned thin along z) tilted 20° about y; sand dropped on it stops within
    0.1 spacing of the contact distance, water slides down it at g sin θ."""
    tilt, centre = 20.0, np.array([0.3, 0.1, 0.15])
    scene = {
        "domain": {"dim": 3, "lower": [0.0] * 3, "upper": [0.6, 0.2, 0.4], "spacing": DX},
        "time": {"duration": 0.2, "frame_every": 0.02},
        "sand": {"friction_angle": PHI},
        "body": [
            {
                "material": "sand",
                "shape": "box",
                "lower": [0.4, 0.05, 0.3],
                "upper": [0.41, 0.06, 0.31],
            },
            {
                "material": "water",
                "shape": "box",
                "lower": [0.5, 0.14, 0.34],
                "upper": [0.51, 0.15, 0.35],
            },
        ],
        "collider": [
            {
                "shape": "mesh",
                "file": str(slab),
                "rotate": [90.0, -tilt, 0.0],
                "translate": centre.tolist(),
            }
        ],
        "output": {"preview": False},
    }
    run = jaxsand.simulate(load_scene(scene), out_dir=None)
    th = math.radians(tilt)
    up = np.array([math.cos(th), 0.0, math.sin(th)])
    normal = np.array([-math.sin(th), 0.0, math.cos(th)])
    t = np.array([float(f["t"]) for f in run.frames])
    for kind in (2, 1):
        x = np.stack([f["x"][f["kind"] == kind][0] for f in run.frames])
        height = (x - centre) @ normal - SLAB[1] / 2
        on = height < CONTACT + 0.1 * DX
        assert on[-5:].all() and np.min(height) > CONTACT - 0.1 * DX
        assert np.max(np.abs(height[on] - CONTACT)) < 0.1 * DX
        s = (x - centre) @ up
        if kind == 2:
            assert np.ptp(s[on]) < 0.05 * DX
        else:
            accel = 2.0 * np.polyfit(t[on], s[on], 2)[0]
            assert accel == pytest.approx(-G * math.sin(th), rel=0.03)


def test_signed_distance_of_a_box_mesh_matches_the_box(slab):
    """The field of the slab mesh (sampled surface, winding-number sign) against the exact
    signed distance of the box it is, at points within two spacings of its top face, in 3D
    (turned thin along z) and in the 2D section: within 0.1 spacing, and 0.03 from the contact
    distance out, where its gradient in x is the face normal."""
    rng = np.random.default_rng(0)
    for dim, rotate, half in ((3, [90.0, 0.0, 0.0], (0.5, 0.2, 0.05)), (2, [0.0] * 3, (0.5, 0.05))):
        lower, upper = np.zeros(dim), np.array([0.6, 0.2, 0.4][:dim])
        centre = np.array([0.3, 0.1, 0.2][:dim])
        table = {"shape": "mesh", "file": str(slab), "rotate": rotate}
        table["translate"] = [*centre, 0.0][:3]
        field, _ = parse_colliders([table], dim, lower, upper, DX, None)
        p = centre + rng.uniform(-1, 1, (400, dim)) * np.array([0.25, 0.05, 0.05][:dim])
        p[:, -1] = centre[-1] + half[-1] + rng.uniform(-2 * DX, 2 * DX, 400)  # near the top
        q = np.abs(p - centre) - np.array(half)
        truth = np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(axis=-1), 0)
        phi, n = collider_distance(field, jnp.asarray(p, jnp.float32))
        error = np.abs(np.asarray(phi) - truth)
        assert np.max(error) < 0.1 * DX, dim
        assert np.max(error[np.abs(truth) >= CONTACT]) < 0.03 * DX, dim  # from the contact out
        assert np.all(np.asarray(n)[:, -1] > 0.999)
        grad = jax.grad(lambda x, f=field: jnp.sum(collider_distance(f, x)[0]))(
            jnp.asarray(p, jnp.float32)
        )
        far = np.abs(truth) >= CONTACT
        assert np.allclose(np.asarray(grad)[far, -1], 1.0, atol=0.05)
        assert field.phi.ndim == dim


def test_bodies_leave_room_for_colliders(slab):
    scene = scene_2d(
        slab,
        25.0,
        [{"material": "water", "shape": "box", "lower": [0.1, 0.1], "upper": [0.5, 0.35]}],
    )
    del scene["domain"]["capacity"]
    sc = load_scene(scene)
    x = np.asarray(sc.state.x)[np.asarray(sc.state.alive)]
    s, height = along_and_height(x, 25.0, CENTRE_2D)
    q = np.abs(np.stack([s, height + SLAB[1] / 2], axis=-1)) - np.array(SLAB[:2]) / 2
    distance = np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(axis=-1), 0)
    assert x.shape[0] > 100 and np.any(height < 0)  # water above and below the slab ...
    assert distance.min() >= CONTACT - 1e-3 * DX  # ... none within the contact distance
    with pytest.raises(SceneError, match=r"\[\[body\]\] 1 \(box\) holds no particles.*collider"):
        load_scene(scene_2d(slab, 25.0, [one("sand", 0.3, 0.15)]))  # inside the slab


def test_a_particle_put_through_a_collider_is_an_error(slab):
    """A particle that crosses the contact layer within one step (here: started inside the
    slab) stops the run with a message saying what to change."""
    scene = scene_2d(slab, 25.0, [one("sand", 0.40, 0.33)])
    sc = load_scene(scene)
    x = sc.state.x.at[0].set(jnp.asarray(CENTRE_2D, jnp.float32))
    with pytest.raises(SimulationError, match=r"into a collider.*lower \[time\] dt"):
        jaxsand.simulate(sc._replace(state=sc.state._replace(x=x)), out_dir=None)


def scene_3d(collider: dict) -> dict:
    """A 3D scene of a water box and the collider."""
    return {
        "domain": {"dim": 3, "lower": [0.0] * 3, "upper": [0.6, 0.2, 0.4], "spacing": DX},
        "time": {"duration": 0.1, "frame_every": 0.1},
        "body": [{"material": "water", "shape": "box", "lower": [0.0] * 3, "upper": [0.1] * 3}],
        "collider": [collider],
    }


@pytest.mark.parametrize(
    "collider, dim, message",
    [
        ({"shape": "cone"}, 3, r"\[\[collider\]\] 1 shape must be one of 'mesh', 'box'"),
        (
            {"shape": "box", "lower": [0, 0, 0], "upper": [1, 1, 1], "radius": 1},
            3,
            "unknown key 'radius'",
        ),
        ({"shape": "box", "lower": [0.5, 0, 0], "upper": [0.4, 1, 1]}, 3, "lower must be < upper"),
        ({"shape": "box", "lower": [2, 2, 2], "upper": [3, 3, 3]}, 3, "lies outside the domain"),
        (
            {"shape": "mesh", "file": "nowhere.stl"},
            3,
            r"\[\[collider\]\] 1 \(mesh 'nowhere.stl'\) file .* not found",
        ),
        ({"shape": "mesh", "file": "SOUP"}, 3, "encloses no volume"),
        ({"shape": "mesh", "file": "SLAB", "scale": -1.0}, 3, "scale must be > 0"),
        (
            {"shape": "mesh", "file": "SLAB", "translate": [0.3, 0.1, 5.0]},
            2,
            "does not cross the plane z = 0",
        ),
    ],
)
def test_bad_colliders_are_clear_errors(slab, collider, dim, message):
    from pathlib import Path

    soup = Path(__file__).parent / "data" / "soup.stl"
    collider = {
        k: ({"SOUP": str(soup), "SLAB": str(slab)}.get(v, v) if k == "file" else v)
        for k, v in collider.items()
    }
    if dim == 2:
        scene = scene_2d(slab, 0.0, [one("water", 0.1, 0.3)])
        scene["collider"] = [collider]
    else:
        scene = scene_3d(collider)
    with pytest.raises(SceneError, match=message):
        load_scene(scene)


def test_one_contact_is_coulomb_friction_and_differentiable():
    """One colliders stage on two particles 0.1 spacing inside the contact layer of a flat box
    collider (top face y = 0.1), moving into it at |v_n| = 0.2 m/s and along it at 0.3 m/s: both
    lose v_n and are put back on the contact distance; sand loses μ |v_n| of its tangential
    speed (μ = tan φ), water none; d v_t / d φ = −|v_n| / cos² φ."""
    from jaxsand.boundary.colliders import colliders_stage
    from jaxsand.core.context import Context
    from jaxsand.core.params import Config, make_params, with_leaf
    from jaxsand.core.state import empty_state

    field, _ = parse_colliders(
        [{"shape": "box", "lower": [0.0, 0.0], "upper": [1.0, 0.1]}],
        2,
        np.zeros(2),
        np.ones(2),
        DX,
        None,
    )
    cfg = Config(2, 2, DX, 3 * DX, 1e-4, (0.0, 0.0), (1.0, 1.0), colliders=field)
    y0 = 0.1 + CONTACT - 0.1 * DX
    state = empty_state(2, 2)._replace(
        x=jnp.array([[0.3, y0], [0.6, y0]], jnp.float32),
        v=jnp.array([[0.3, -0.2], [0.3, -0.2]], jnp.float32),
        kind=jnp.array([2, 1], jnp.int32),
        mass=jnp.ones(2, jnp.float32),
    )
    phi = math.radians(PHI)

    def after(friction_angle):
        params = with_leaf(make_params(), "sand.friction_angle", friction_angle)
        ctx, report = colliders_stage(Context(state=state, nbrs=None, params=params, cfg=cfg))
        return ctx.state, report

    out, report = after(phi)
    x, v = np.asarray(out.x), np.asarray(out.v)
    assert np.allclose(x[:, 1], 0.1 + CONTACT, atol=1e-6) and np.allclose(v[:, 1], 0.0, atol=1e-6)
    assert v[0, 0] == pytest.approx(0.3 - math.tan(phi) * 0.2, rel=1e-5)  # sand: Coulomb
    assert v[1, 0] == pytest.approx(0.3, rel=1e-6)  # water: free slip
    assert x[0, 0] == pytest.approx(0.3 - 1e-4 * math.tan(phi) * 0.2, abs=1e-7)
    assert float(report.max_depth) == pytest.approx(0.1 * DX, rel=1e-3)
    slope = jax.grad(lambda a: after(a)[0].v[0, 0])(jnp.float32(phi))
    assert float(slope) == pytest.approx(-0.2 / math.cos(phi) ** 2, rel=1e-4)


def test_open_mesh_collider_has_the_inside_of_the_mesh_body():
    """The open Stanford bunny (5 holes) as a collider: the sign of its field agrees with the
    winding-number inside test that samples mesh bodies, at random points farther than a grid
    cell from its surface (the field's sign is computed once per region away from it)."""
    from pathlib import Path

    from jaxsand.scene.colliders import CELL
    from jaxsand.scene.mesh import contains

    file = Path(__file__).parent / "data" / "bunny.ply"
    placement = {"rotate": [90.0, 0.0, 0.0], "translate": [0.1, 0.1, -0.03]}
    lower, upper = np.zeros(3), np.full(3, 0.2)
    field, infos = parse_colliders(
        [{"shape": "mesh", "file": str(file), **placement}], 3, lower, upper, DX, None
    )
    assert infos[0].mesh.holes == 5 and not infos[0].mesh.watertight
    rng = np.random.default_rng(1)
    p = rng.uniform(0.02, 0.18, (3000, 3))
    phi = np.asarray(collider_distance(field, jnp.asarray(p, jnp.float32))[0])
    from jaxsand.scene.bodies import place_mesh
    from jaxsand.scene.table import Table

    mesh = place_mesh(
        Table("bunny", {"file": str(file), **placement}, ("file", "rotate", "translate")), None
    )
    clear = np.abs(phi) > CELL * DX
    inside = contains(mesh, p[clear])
    assert 200 < inside.sum() < clear.sum() - 200  # points on both sides
    assert np.array_equal(phi[clear] < 0, inside)


def test_previews_draw_the_colliders(dropped, dropped_out):
    """The run wrote OUT/colliders.npz; its preview, and the one `jaxsand render` redraws,
    show the slab in the colliders' grey over about the share of the panel it covers."""
    from matplotlib.colors import to_rgba
    from PIL import Image

    from jaxsand.driver import redraw
    from jaxsand.render import SOLID

    assert (dropped_out / "colliders.npz").is_file()
    grey = (np.array(to_rgba(SOLID)[:3]) * 255).round()

    def grey_share(path):
        rgb = np.asarray(Image.open(path).convert("RGB")).astype(float)
        return np.mean(np.all(np.abs(rgb - grey) < 2, axis=-1))

    first = grey_share(dropped_out / "preview.png")
    (dropped_out / "preview.png").unlink()
    redraw(dropped_out)
    assert grey_share(dropped_out / "preview.png") == pytest.approx(first)
    # the slab fills about 40 % of the 0.6 x 0.4 m domain; the panels a good part of the image
    assert 0.05 < first < 0.4
