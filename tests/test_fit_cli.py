"""`jaxsand fit` and `jaxsand sweep` on a tiny 2D sand column: what they write, and a clear error
for each bad input (a table)."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fitting import cli
from jaxsand import driver, load_scene

pytestmark = pytest.mark.xdist_group("fit_cli")  # one worker runs its fixture once

JAXSAND = str(Path(sys.executable).with_name("jaxsand"))

COLUMN = """
name = "tiny_column"
[domain]
dim = 2
lower = [0.0, 0.0]
upper = [0.2, 0.06]
spacing = 0.01
[time]
duration = 0.1
frame_every = 0.05
[water]
speed_of_sound = 7.0
[sand]
friction_angle = {phi}
cohesion = {c}
[[body]]
material = "sand"
shape = "box"
lower = [0.0, 0.0]
upper = [0.05, 0.04]
[output]
formats = ["npz"]
preview = false
"""


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """The tiny column's scene file (φ 30°, c 50 Pa), a run of it at φ 34° as a target folder,
    a target CSV, a water scene, a 3D scene and the column with too little neighbor room."""
    root = tmp_path_factory.mktemp("fit")
    scene = root / "column.toml"
    scene.write_text(COLUMN.format(phi=30.0, c=50.0))
    truth = root / "truth.toml"
    truth.write_text(COLUMN.format(phi=34.0, c=50.0))
    driver.simulate(load_scene(truth), root / "target", progress=False)
    good = root / "profiles.csv"
    good.write_text("t,material,x,h\n0.05,sand,0.0,0.04\n0.05,sand,0.05,0.04\n0.05,sand,0.06,0\n")
    water = root / "water.csv"
    water.write_text("t,material,x,h\n0.05,water,0.0,0.04\n0.05,water,0.1,0.0\n")
    late = root / "late.csv"
    late.write_text("t,material,x,h\n0.07,sand,0.0,0.04\n0.07,sand,0.1,0.0\n")
    held = root / "absorbed.csv"
    held.write_text("t,material,x,h\n0.05,sand,0.0,0.04\n0.05,sand,0.06,0\n"
                    "0.05,absorbed,0.0,0.001\n0.05,absorbed,0.06,0\n")  # fmt: skip
    columns = root / "columns.csv"
    columns.write_text("time,what,x\n0.05,sand,0.0\n")
    wide = root / "wide.csv"
    wide.write_text("t,material,x,h\n0.05,sand,-0.5,0.04\n0.05,sand,0.5,0.0\n")
    three = root / "three.toml"
    three.write_text(
        COLUMN.format(phi=30.0, c=50.0)
        .replace("dim = 2", "dim = 3")
        .replace("[0.0, 0.0]", "[0.0, 0.0, 0.0]")
        .replace("[0.2, 0.06]", "[0.2, 0.06, 0.06]")
        .replace("[0.05, 0.04]", "[0.05, 0.04, 0.04]")
    )
    crowded = root / "crowded.toml"
    crowded.write_text(COLUMN.format(phi=30.0, c=50.0) + "[neighbors]\ncapacity = 4\n")
    return {
        "scene": scene, "crowded": crowded, "target": root / "target", "csv": good,
        "water": water, "late": late, "columns": columns, "wide": wide, "absorbed": held,
        "three": three, "missing": root / "none.csv",
    }  # fmt: skip


def test_fit_writes_result_loss_and_profile_plots(files, tmp_path):
    """A fit of φ to the run at 34° from 30° (at most 3 steps of the defaults, Gauss–Newton on
    secant gradients) writes result.json keyed by the name given, in degrees, with a finite std
    that holds the scatter of jittered runs, one loss per step, that moved φ towards 34°."""
    out = tmp_path / "fit"
    args = ["--params", "friction_angle", "--steps", "3", "-q", "-o", str(out)]
    status = cli.main(["fit", str(files["scene"]), "--target", str(files["target"]), *args])
    assert status == 0
    result = json.loads((out / "result.json").read_text())
    assert (result["optimizer"], result["gradient"]) == ("gauss-newton", "secant")
    assert set(result["params"]) == set(result["std"]) == {"friction_angle"}
    assert 1 <= len(result["loss"]) == result["steps"] <= 3
    assert result["init"]["friction_angle"] == pytest.approx(30.0, abs=1e-4)
    assert 30.5 < result["params"]["friction_angle"] < 38.0
    assert np.isfinite(result["std"]["friction_angle"])
    assert 0.0 < result["std_starts"]["friction_angle"] <= result["std"]["friction_angle"]
    assert (out / "loss.png").stat().st_size > 0 and (out / "profiles.png").stat().st_size > 0


def test_fit_from_disordered_packings(files, tmp_path):
    """With --packings 2 every set runs from two packings: the fit of φ to the run at 34° from
    30° (2 steps) moves towards 34°, and its profiles plot the mean of the two packings."""
    out = tmp_path / "fit"
    args = ["--params", "friction_angle", "--steps", "2", "--packings", "2", "-q", "-o", str(out)]
    status = cli.main(["fit", str(files["scene"]), "--target", str(files["target"]), *args])
    assert status == 0
    result = json.loads((out / "result.json").read_text())
    assert 30.5 < result["params"]["friction_angle"] < 38.0
    assert np.isfinite(result["std"]["friction_angle"])
    assert (out / "profiles.png").stat().st_size > 0


def test_a_fit_run_that_raises_a_flag_is_nan_and_check_run_says_what_to_change(files):
    """A fit's run whose neighbor lists overflow has NaN residuals (and derivatives:
    test_fitting's poisoned frames), so the fit cannot take it for a number, and
    ``check_run``, which the CLI's fit calls at such a step, raises the SimulationError that
    says what to change; the problem as built runs clean."""
    import jax
    import jax.numpy as jnp

    from fitting import parameters as fp
    from fitting.problem import check_run, densities_of, make_problem, profile_grid, residuals
    from fitting.targets import from_run
    from jaxsand.core.errors import SimulationError

    scene = load_scene(files["scene"])
    bins, width = profile_grid(scene)
    target = from_run(files["target"], bins, width, densities_of(scene))
    problem = make_problem(scene, fp.lookup("friction_angle"), target)
    check_run(problem, [30.0])
    small = scene._replace(cfg=scene.cfg.replace(neighbors={"capacity": 4}))
    tiny = problem._replace(scene=small)
    v = jnp.asarray([30.0])
    assert np.all(np.isnan(np.asarray(jax.jit(lambda a: residuals(tiny, a))(v))))
    with pytest.raises(SimulationError, match=r"at friction_angle = 30 deg.*raise \[neighbors\]"):
        check_run(tiny, [30.0])


def test_sweep_writes_one_row_per_set_and_a_heatmap(files, tmp_path):
    """A 2 × 2 sweep over (φ, c) writes four rows whose runout falls as φ rises."""
    out = tmp_path / "sweep"
    status = cli.main(["sweep", str(files["scene"]), "--grid", "friction_angle=25:40:2",
                       "--grid", "cohesion=0:50:2", "-q", "-o", str(out)])  # fmt: skip
    assert status == 0
    rows = list(csv.DictReader(open(out / "sweep.csv")))
    assert len(rows) == 4
    assert set(rows[0]) == {"friction_angle [deg]", "cohesion [Pa]", "runout [m]",
                            "centroid_x [m]", "height [m]"}  # fmt: skip
    runout = {(float(r["friction_angle [deg]"]), float(r["cohesion [Pa]"])): float(r["runout [m]"])
              for r in rows}  # fmt: skip
    assert runout[(25.0, 0.0)] > runout[(40.0, 0.0)]
    assert (out / "heatmap.png").stat().st_size > 0


def test_sweep_from_disordered_packings_writes_their_mean(files, tmp_path):
    """``--packings 2``: each row holds the mean of the measures of the runs from the two
    packings (``fitting.runs.packings``), which differ from each other and from the lattice's
    run."""
    import jax
    import jax.numpy as jnp

    from fitting import parameters as fp
    from fitting.runs import packings

    out = tmp_path / "sweep"
    status = cli.main(["sweep", str(files["scene"]), "--grid", "cohesion=0:50:2", "--packings",
                       "2", "-q", "-o", str(out)])  # fmt: skip
    assert status == 0
    rows = {float(r["cohesion [Pa]"]): r for r in csv.DictReader(open(out / "sweep.csv"))}
    scene = load_scene(files["scene"])
    parameters = fp.lookup("cohesion")
    stack = lambda s: jax.tree.map(lambda a: a[None], s)  # noqa: E731  one start, stacked
    one = jax.jit(lambda s: cli.observables(scene, jnp.asarray([50.0]), parameters, stack(s)))
    each = [one(s)["runout"] for s in packings(scene.state, scene.cfg.spacing, 2)]
    lattice = one(scene.state)["runout"]
    print(f"runout at 50 Pa: packings {each}, lattice {lattice}")
    assert float(rows[50.0]["runout [m]"]) == pytest.approx(float(np.mean(each)), rel=1e-4)
    assert abs(float(each[0] - each[1])) > 1e-5 and abs(float(each[0] - lattice)) > 1e-5


BAD = [
    (["fit", "{scene}", "--target", "{target}", "--params", "density"], "unknown parameter"),
    (["fit", "{scene}", "--target", "{target}", "--params", "cohesion,cohesion"], "named twice"),
    (["fit", "{scene}", "--target", "{target}", "--params", "cohesion", "--init", "c=3"],
     "NAME=VALUE"),
    (["fit", "{scene}", "--target", "{target}", "--params", "cohesion", "--init", "cohesion=x"],
     "must be a number"),
    (["fit", "{scene}", "--target", "{target}", "--params", "cohesion", "--init", "cohesion=0"],
     "log scale"),
    (["fit", "{scene}", "--target", "{target}", "--params", "friction_angle", "--init",
      "friction_angle=75"], "outside the interval"),
    (["fit", "{scene}", "--target", "{missing}", "--params", "cohesion"], "neither"),
    (["fit", "{scene}", "--target", "{water}", "--params", "cohesion"], "same materials"),
    (["fit", "{scene}", "--target", "{late}", "--params", "cohesion"], "not frame times"),
    (["fit", "{scene}", "--target", "{absorbed}", "--params", "cohesion"], "not porous"),
    (["fit", "{scene}", "--target", "{target}", "--params", "permeability"],
     "acts only in porous sand"),
    (["fit", "{scene}", "--target", "{columns}", "--params", "cohesion"], "needs the columns"),
    (["fit", "{scene}", "--target", "{wide}", "--params", "cohesion"], "outside the scene"),
    (["fit", "{three}", "--target", "{csv}", "--params", "cohesion"], "2D scene"),
    (["fit", "{missing}", "--target", "{csv}", "--params", "cohesion"], "cannot read scene"),
    (["fit", "{scene}", "--target", "{target}", "--params", "cohesion", "--start-grid",
      "friction_angle=20:30:2"], "not among --params"),
    (["fit", "{scene}", "--target", "{target}", "--params", "cohesion", "--start-grid",
      "cohesion=0:30:2"], "log scale"),
    (["fit", "{scene}", "--target", "{target}", "--params", "cohesion", "--std-starts", "1"],
     "0 or at least 2"),
    (["fit", "{scene}", "--target", "{target}", "--params", "cohesion", "--packings", "1"],
     "--packings must be 0 or at least 2"),
    (["fit", "{scene}", "--target", "{target}", "--params", "cohesion", "--packings", "2",
      "--std-starts", "4"], "leave --std-starts out"),
    (["sweep", "{scene}", "--grid", "cohesion=0:500"], "NAME=LOW:HIGH:COUNT"),
    (["sweep", "{scene}", "--grid", "cohesion=500:0:3"], "HIGH > LOW"),
    (["sweep", "{scene}", "--grid", "porosity=0:1:3"], "unknown parameter"),
    (["sweep", "{scene}", "--grid", "friction_angle=10:95:3"], "(0, 90)"),
    (["sweep", "{scene}", "--grid", "permeability=1e-10:1e-9:2"], "acts only in porous sand"),
    (["sweep", "{scene}", "--grid", "cohesion=-5:5:3"], ">= 0"),
    (["sweep", "{scene}", "--grid", "cohesion=0:5:3", "--grid", "cohesion=0:9:2"], "two --grid"),
    (["sweep", "{scene}", "--grid", "cohesion=0:5:3", "--packings", "1"],
     "--packings must be 0 or at least 2"),
    (["sweep", "{crowded}", "--grid", "cohesion=0:50:2"],
     "2 of 2 sets have NaN rows in sweep.csv: simulation stopped (the sweep's run at "
     "cohesion = 0)"),
]  # fmt: skip


@pytest.mark.parametrize("args, message", BAD, ids=[" ".join(a[2:]) for a, _ in BAD])
def test_bad_input_is_a_clear_error(files, args, message, capsys, tmp_path):
    argv = [a.format(**files) for a in args] + ["-q", "-o", str(tmp_path / "o")]
    assert cli.main(argv) == 1
    err = capsys.readouterr().err
    assert err.startswith("jaxsand: error:") and message in err, err


def test_console_script_has_fit_and_sweep(files):
    """The installed `jaxsand` command knows fit and sweep (a bad grid fails before any run)."""
    proc = subprocess.run([JAXSAND, "sweep", str(files["scene"]), "--grid", "cohesion=1:0:2"],
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert proc.returncode == 1 and "HIGH > LOW" in proc.stderr
    proc = subprocess.run([JAXSAND, "--help"], capture_output=True, text=True, timeout=300)
    assert all(c in proc.stdout for c in ("run", "render", "fit", "sweep"))
