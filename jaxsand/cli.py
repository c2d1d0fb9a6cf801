"""Command line: ``jaxsand run [SCENE.toml] [-o OUT] [--resume]`` and ``jaxsand render OUT``.

The ``jaxsand`` console script is ``fitting.cli.main``, which adds ``fit`` and ``sweep`` to
these commands (``parser`` and ``dispatch`` are its hooks; jaxsand never imports fitting).

Without a scene file, ``run`` runs the embedded default scene (a 3D dam break). Bad input and
failed runs exit with status 1 and a one-line message that says what to change; a run stopped
by Ctrl-C exits with status 130 and prints the command that continues it.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

import numpy as np

from .core.errors import SimulationError
from .core.state import FREE
from .driver import Interrupted, redraw, simulate
from .io import OutputError
from .scene import DEFAULT_SCENE, SceneError, load_scene


def parser():
    """The argument parser of ``run`` and ``render``, and its subparsers (for more commands)."""
    parser = argparse.ArgumentParser(
        prog="jaxsand", description="Differentiable SPH simulation of water and sand."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="simulate a scene; write frames, preview and summary")
    run.add_argument(
        "scene", nargs="?", help="scene TOML file (default: the embedded 3D dam break)"
    )
    run.add_argument("-o", "--out", help="output folder (default: ./out/<scene name>)")
    run.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    run.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in the output folder from its last checkpoint",
    )
    render = sub.add_parser(
        "render", help="draw preview.png and animation.gif again from the frames of a run"
    )
    render.add_argument("out", help="output folder of a run")
    return parser, sub


def _resume_command(scene_file: str | None, out: Path) -> str:
    """The command line that continues the run of ``scene_file`` in ``out``."""
    scene = [scene_file] if scene_file else []
    return shlex.join(["jaxsand", "run", *scene, "-o", str(out), "--resume"])


def run(scene_file: str | None, out_dir: str | None, quiet: bool, resume: bool = False) -> int:
    """Load, simulate and report; returns the exit status."""
    try:
        scene = load_scene(scene_file if scene_file else DEFAULT_SCENE)
    except SceneError as e:
        print(f"jaxsand: error: {e}", file=sys.stderr)
        return 1
    out = Path(out_dir) if out_dir else Path("out") / scene.name
    n = int(np.sum(np.asarray(scene.state.kind) != FREE))
    print(
        f"{scene.name}: {n} particles in {scene.cfg.dim}D, {scene.n_frames} frames of "
        f"{scene.steps_per_frame} steps (dt = {scene.cfg.dt:.3g} s) -> {out}"
    )
    try:
        summary = simulate(scene, out, progress=not quiet, resume=resume).summary
    except (SimulationError, OutputError) as e:
        print(f"jaxsand: error: {e}", file=sys.stderr)
        return 1
    except Interrupted as e:
        print(
            f"jaxsand: interrupted after frame {e.frame}; continue with: "
            f"{_resume_command(scene_file, out)}",
            file=sys.stderr,
        )
        return 130
    except KeyboardInterrupt:
        print(
            f"jaxsand: interrupted; the finished frames are in {out}; continue from the last "
            f"checkpoint with: {_resume_command(scene_file, out)}",
            file=sys.stderr,
        )
        return 130
    formats = scene.output["formats"]
    written = [
        f"{out / 'frames'}/*.npz" if "npz" in formats else None,
        f"{out / 'vtk' / 'frames.pvd'}" if "vtk" in formats else None,
        f"{out / 'surfaces' / 'surfaces.pvd'}"
        if "surface" in formats and scene.cfg.dim == 3
        else None,
        f"{out / 'preview.png'}, {out / 'animation.gif'}" if scene.output["preview"] else None,
        f"{out / 'summary.json'}",
    ]
    print("wrote " + ", ".join(w for w in written if w))
    print(
        f"{summary['ms_per_step']:.3g} ms/step over {summary['steps']} steps "
        f"(compile {summary['compile_s']:.1f} s, wall {summary['wall_time_s']:.1f} s)"
    )
    return 0


def render(out_dir: str) -> int:
    """Redraw the previews of the run in ``out_dir``; returns the exit status."""
    try:
        paths = redraw(out_dir)
    except OutputError as e:
        print(f"jaxsand: error: {e}", file=sys.stderr)
        return 1
    print("wrote " + ", ".join(str(p) for p in paths))
    return 0


def dispatch(args: argparse.Namespace) -> int:
    """Run the command ``args`` name (``run`` or ``render``); returns the exit status."""
    if args.command == "render":
        return render(args.out)
    return run(args.scene, args.out, args.quiet, args.resume)


def main(argv: list[str] | None = None) -> int:
    """``run`` and ``render`` from the command line ``argv``; returns the exit status."""
    return dispatch(parser()[0].parse_args(argv))
