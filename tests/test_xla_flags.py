"""XLA's CPU options that importing jaxsand sets (jaxsand.core.xla)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from importlib import metadata

import pytest

from jaxsand.core import xla


@pytest.mark.parametrize(
    "flags, version, added",
    [
        ("", "0.10.2", True),
        ("--xla_force_host_platform_device_count=4", "0.11.0", True),
        ("", "0.11.1.dev20260901", True),
        ("", "0.10.2rc1", True),
        ("--xla_cpu_experimental_ynn_fusion_type=", "0.10.2", False),  # the user's own choice
        ("", "0.10.1", False),  # before the regression
        ("", "0.12.0", False),  # not known to read the option: an unknown one aborts the process
        ("", None, False),  # no jaxlib
    ],
)
def test_the_option_is_added_only_where_it_is_read_and_not_set(flags, version, added):
    assert xla.wanted(flags, version) is added


CHILD = """
import json, os
import jaxsand
import jax, jax.numpy as jnp
text = jax.jit(lambda a: jnp.sum(a * a, axis=-1)).lower(jnp.ones((8192, 3))).compile().as_text()
print(json.dumps({"flags": os.environ.get("XLA_FLAGS", ""), "ynn": "__ynn_fusion" in text}))
"""


def _child(flags: str) -> dict:
    env = dict(os.environ, XLA_FLAGS=flags)
    out = subprocess.run([sys.executable, "-c", CHILD], env=env, capture_output=True, text=True,
                         check=True)  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_importing_jaxsand_keeps_large_reductions_off_ynnpack_and_keeps_other_flags():
    """In a fresh process, a user's XLA_FLAGS survive and a reduction over 8,192 rows compiles
    to XLA's own loop, not to a YNNPACK fusion (where the installed jaxlib reads the option)."""
    if not xla.wanted("", metadata.version("jaxlib")):
        pytest.skip(f"jaxlib {metadata.version('jaxlib')} does not read {xla.OPTION}")
    got = _child("--xla_force_host_platform_device_count=2")
    assert got["flags"].split() == ["--xla_force_host_platform_device_count=2", xla.FLAG]
    assert not got["ynn"]
