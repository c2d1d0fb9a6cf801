"""The water benchmark of this tree against another revision, in one run.

Checks the revision out into a temporary git worktree and runs each tree's own
``benchmarks/water_step.py`` (the 35k-particle 3D dam break) in turn, ``--rounds`` times,
alternating, so that both see the same load of the machine; prints the median ms per step of
every run, the median of each tree over the rounds and their ratio.

    python benchmarks/compare_revision.py b366872 --rounds 3
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
ROW = re.compile(r"^\|\s*\w+\s*\|\s*(\d+)\s*\|\s*([\d.]+)\s*\|")


def run(tree: Path, extra: list[str]) -> tuple[int, float, str]:
    """(particles, median ms per step, the table row) of one run of ``tree``'s benchmark."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    out = subprocess.run(
        [sys.executable, str(tree / "benchmarks" / "water_step.py"), *extra],
        cwd=tree, env=env, capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    for line in out.splitlines():
        m = ROW.match(line)
        if m:
            return int(m.group(1)), float(m.group(2)), line
    raise RuntimeError(f"no result row in the output of {tree}:\n{out}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("revision", help="the git revision to compare against")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--chunks", type=int, default=10)
    args = ap.parse_args()
    extra = ["--chunks", str(args.chunks)]
    with tempfile.TemporaryDirectory() as tmp:
        other = Path(tmp) / "other"
        subprocess.run(
            ["git", "worktree", "add", "--detach", str(other), args.revision],
            cwd=ROOT, check=True, capture_output=True,
        )  # fmt: skip
        try:
            times = {"this tree": [], args.revision: []}
            for k in range(args.rounds):
                for name, tree in ((args.revision, other), ("this tree", ROOT)):
                    n, ms, row = run(tree, extra)
                    times[name].append(ms)
                    print(f"round {k + 1}, {name}: {row}", flush=True)
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(other)], cwd=ROOT)
    med = {name: float(np.median(t)) for name, t in times.items()}
    for name, m in med.items():
        print(f"{name}: median {m:.1f} ms/step over {args.rounds} rounds ({n} particles)")
    print(f"this tree / {args.revision}: {med['this tree'] / med[args.revision]:.3f}")


if __name__ == "__main__":
    main()
