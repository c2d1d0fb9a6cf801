"""The step as a pipeline of stages: a stage added to ``pipeline.STAGES`` runs in every step, its
report is accumulated over steps as it declares and its flag becomes an error that says what to
change, with nothing else of jaxsand edited."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsand import load_scene, pipeline
from jaxsand import rollout as ro
from jaxsand.core.context import Context, stage
from jaxsand.core.diagnostics import FLAGS, MAX, OR, SUM, new_flag, set_if
from jaxsand.core.errors import SimulationError, check


class NoOpReport(NamedTuple):
    """What the no-op stage reports: flags, the steps it ran and the most particles it saw."""

    flags: jnp.ndarray
    steps: jnp.ndarray
    particles: jnp.ndarray

    REDUCE = {"flags": OR, "steps": SUM, "particles": MAX}


TOO_MANY = new_flag(
    "no-op: too many particles",
    lambda diag, cfg: (
        f"the no-op stage saw {int(diag['noop'].particles)} particles; raise its limit"
    ),
)


def make_noop(limit: int):
    @stage("noop")
    def noop(ctx: Context):
        n = jnp.sum(ctx.state.alive).astype(jnp.int32)
        return ctx, NoOpReport(set_if(n > limit, TOO_MANY), jnp.int32(1), n)

    return noop


@pytest.fixture
def scene(tiny_dict):
    return load_scene(tiny_dict)


def test_a_no_op_stage_changes_nothing_and_reports_over_steps(scene, monkeypatch):
    state, nbrs, _ = ro.initialize_jit(scene.state, scene.params, scene.cfg)

    def seven_steps():  # a new function for each pipeline: a jit traces it afresh
        return jax.jit(lambda s, n, p: ro.advance(s, n, p, scene.cfg, 7))(state, nbrs, scene.params)

    want, _, base = seven_steps()
    n = int(jnp.sum(state.alive))
    stages = list(pipeline.STAGES)
    stages.insert(stages.index(pipeline.water.densities_stage) + 1, make_noop(limit=10**6))
    monkeypatch.setattr(pipeline, "STAGES", tuple(stages))
    got, _, diag = seven_steps()
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert set(diag) == set(base) | {"noop"}
    assert int(diag["noop"].steps) == 7 and int(diag["noop"].particles) == n
    check(diag, scene.cfg)  # nothing raised


def test_a_stage_flag_becomes_an_error_with_its_message(scene, monkeypatch):
    state, nbrs, _ = ro.initialize_jit(scene.state, scene.params, scene.cfg)
    monkeypatch.setattr(pipeline, "STAGES", pipeline.STAGES + (make_noop(limit=3),))
    _, _, diag = ro.advance(state, nbrs, scene.params, scene.cfg, 2)
    assert any(f.bit == TOO_MANY for f in FLAGS)
    with pytest.raises(SimulationError, match="no-op stage saw .* particles; raise its limit"):
        check(diag, scene.cfg)


def test_a_rollout_saves_frames_of_the_output_contract(scene):
    """rollout: a Frame (x, v, kind, mass, absorbed, saturation; no neighbor list) every
    save_every steps, the last one the final state, which is advance's."""
    from jaxsand.core.state import Frame

    state, nbrs, _ = ro.initialize_jit(scene.state, scene.params, scene.cfg)
    final, _, frames, diags = ro.rollout_jit(
        state, nbrs, scene.params, scene.cfg, n_steps=6, save_every=3
    )
    want, _, _ = ro.advance_jit(state, nbrs, scene.params, scene.cfg, 6)
    assert isinstance(frames, Frame) and Frame._fields == (
        "x",
        "v",
        "kind",
        "mass",
        "absorbed",
        "saturation",
    )
    assert frames.x.shape == (2,) + state.x.shape and diags["neighbors"].rebuilds.shape == (2,)
    np.testing.assert_array_equal(np.asarray(frames.x[-1]), np.asarray(final.x))
    np.testing.assert_allclose(np.asarray(final.x), np.asarray(want.x), atol=1e-6)
    assert not np.allclose(np.asarray(frames.x[0]), np.asarray(state.x))  # it moved
    with pytest.raises(ValueError, match="multiple of save_every"):
        ro.rollout(state, nbrs, scene.params, scene.cfg, n_steps=7, save_every=3)
