"""XLA's CPU options, set before jax starts its CPU client (importing jaxsand does it).

jaxlib 0.10.2 and 0.11 hand a reduction over some thousands of elements to a YNNPACK fusion
(jax-ml/jax#37465). A pair sum reduces over the pair vector's components inside its loop over
neighbor slots, so past about 2,000 particles every slot of every pass went through one: a 2D
water step of 18,048 particles on the "jax" backend took 158 ms with those fusions and 13 ms
without (``benchmarks/cpu_reductions.py``; docs/benchmarks.md). jaxsand therefore adds
``--xla_cpu_experimental_ynn_fusion_type=-reduce`` to ``XLA_FLAGS``, which keeps reductions on
XLA's own loop emitter and leaves YNNPACK the rest, where

- the installed jaxlib is one of the releases known to read the option (an unknown option
  aborts the process), and
- ``XLA_FLAGS`` does not set the option already (a user's own choice stands).

The option takes effect only if jax has not started its CPU client yet, as with every XLA flag:
import jaxsand before the first jax computation.
"""

from __future__ import annotations

import os
import re
from importlib import metadata

OPTION = "xla_cpu_experimental_ynn_fusion_type"
FLAG = f"--{OPTION}=-reduce"
RELEASES = ((0, 10, 2), (0, 12, 0))  # jaxlib [first, end): with the regression, reading OPTION


def _release(version: str) -> tuple[int, ...]:
    """The leading numbers of a version: "0.10.2" -> (0, 10, 2), "0.11.0rc1" -> (0, 11, 0)."""
    return tuple(int(n) for n in re.findall(r"\d+", re.match(r"[\d.]*", version).group())[:3])


def wanted(flags: str, jaxlib_version: str | None) -> bool:
    """Whether ``FLAG`` should be added to XLA_FLAGS ``flags`` under jaxlib ``jaxlib_version``
    (None: not installed)."""
    if jaxlib_version is None or OPTION in flags:
        return False
    first, end = RELEASES
    return first <= _release(jaxlib_version) < end


def set_cpu_flags() -> None:
    """Add ``FLAG`` to the environment's XLA_FLAGS where ``wanted``."""
    try:
        version = metadata.version("jaxlib")
    except metadata.PackageNotFoundError:
        version = None
    flags = os.environ.get("XLA_FLAGS", "")
    if wanted(flags, version):
        os.environ["XLA_FLAGS"] = f"{flags} {FLAG}".strip()
