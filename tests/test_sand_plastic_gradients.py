"""Gradients, recompilation and vmap of the elastoplastic sand law through the full step.

The derivative of a run's loss with respect to c (reverse mode, the JAX backend end to end:
``fitting.runs``) against its central secants over a whole small cohesive collapse
(``fitting.gradient_check``); one compilation for new Params; a vmapped batch of Params equal to
single runs.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from test_sand_validation import sand_scene

from fitting.gradient_check import gradient_check
from fitting.profiles import height_profile, profile_loss
from fitting.runs import frames, parameter_loss
from jaxsand import rollout as ro
from jaxsand.core.params import with_leaf
from jaxsand.core.state import SAND

PLASTIC = "elastoplastic"
DX = 0.01


def small_collapse(cohesion: float):
    """A 6 × 6 column of sand (6 cm) against the left wall, collapsing to the right."""
    return sand_scene(
        (0.24, 0.09), DX, [((0.0, 0.0), (0.06, 0.06))], cohesion=cohesion, model=PLASTIC
    )


def profiles(frame_stack, bins):
    return jax.vmap(lambda x, k, m: height_profile(x, k, m, SAND, 1600.0, bins, 2 * DX))(
        frame_stack.x, frame_stack.kind, frame_stack.mass
    )


def test_cohesion_gradient_follows_the_secant_over_a_whole_collapse():
    """Over a whole small cohesive collapse (0.4 s, to rest), the reverse-mode d(loss)/dc of a
    profile loss at every frame is within 35 % of the secant over ±20 Pa and has its sign
    (``fitting.gradient_check``); the secants over ±10 and ±20 Pa agree in sign; forward mode
    (``jax.jvp``) gives the same derivative."""
    scene = small_collapse(100.0)
    bins = jnp.arange(0.0, 0.24, DX) + 0.5 * DX
    n = round(0.4 / scene.cfg.dt / 10) * 10
    target_scene = scene._replace(params=with_leaf(scene.params, "sand.cohesion", 60.0))
    target = profiles(frames(target_scene, target_scene.params, n, n // 10), bins)
    loss = parameter_loss(
        scene,
        "sand.cohesion",
        lambda fr: profile_loss(profiles(fr, bins), target, 0.06),
        n,
        n // 10,
    )
    check = gradient_check(jax.jit(loss), 100.0, [10.0, 20.0], name="c", show=False)
    assert np.all(check.secants > 0), check.table("c")
    assert 0.65 <= check.ratios[-1] <= 1.35, check.table("c")
    # forward mode (calibrate's default) is the same derivative through the nested checkpoints
    value, tangent = jax.jit(lambda c: jax.jvp(loss, (c,), (jnp.ones_like(c),)))(100.0)
    np.testing.assert_allclose(float(tangent), check.gradient, rtol=1e-3)
    np.testing.assert_allclose(float(value), check.value, rtol=1e-6)


def test_step_compiles_once_for_new_params_and_vmaps():
    """``rollout.advance`` jitted compiles once for new φ, c and E; a vmapped batch of three
    cohesions gives the three single runs' positions (allclose)."""
    scene = small_collapse(0.0)
    fn = jax.jit(ro.advance, static_argnames=("cfg", "n_steps"))
    s0, nbrs, _ = ro.initialize_jit(scene.state, scene.params, scene.cfg)
    a = jax.block_until_ready(fn(s0, nbrs, scene.params, scene.cfg, 20))
    size = fn._cache_size()
    p2 = with_leaf(scene.params, "sand.friction_angle", 0.7)
    p2 = with_leaf(with_leaf(p2, "sand.cohesion", 200.0), "sand.youngs_modulus", 3.0e5)
    b = jax.block_until_ready(fn(s0, nbrs, p2, scene.cfg, 20))
    assert fn._cache_size() == size
    assert not np.allclose(np.asarray(a[0].x), np.asarray(b[0].x))

    cohesions = jnp.asarray([0.0, 150.0, 600.0])
    cfg = scene.cfg.replace(backend="jax")  # vmap runs the JAX sums

    def run(c):
        p = with_leaf(scene.params, "sand.cohesion", c)
        s, n, _ = ro.initialize(scene.state, p, cfg)
        return ro.advance(s, n, p, cfg, 60)[0].x

    batch = np.asarray(jax.jit(jax.vmap(run))(cohesions))
    single = np.stack([np.asarray(jax.jit(run)(c)) for c in cohesions])
    np.testing.assert_allclose(batch, single, atol=1e-5)
    assert np.abs(single[0] - single[2]).max() > 1e-4  # cohesion changed the run


def test_kept_states_give_the_checkpointed_gradient_and_vmap():
    """Reverse mode through a rollout whose last steps keep their States
    (``rollout.kept_rollout``: their neighbor lists rebuilt from the kept States), vmapped over
    two (φ, c), equals reverse mode through the nested checkpoints in φ and c, run by run, over
    the first 0.12 s of a collapse whose kept steps rebuild their lists; new values do not
    recompile it."""
    scene = small_collapse(100.0)
    bins = jnp.arange(0.0, 0.24, DX) + 0.5 * DX
    every = round(0.03 / scene.cfg.dt)
    n, kept = 4 * every, 3 * every
    cfg = scene.cfg.replace(backend="jax")

    def loss(theta, kept):
        p = with_leaf(scene.params, "sand.friction_angle", theta[0])
        p = with_leaf(p, "sand.cohesion", theta[1])
        s, nbrs, _ = ro.initialize(scene.state, p, cfg)
        s, _, fr, diags = ro.rollout(s, nbrs, p, cfg, n, every, kept)
        value = jnp.sum(profiles(fr, bins) ** 2) + jnp.sum(s.v**2)
        return value, diags["neighbors"].rebuilds

    thetas = jnp.asarray([[np.deg2rad(30.0), 100.0], [np.deg2rad(28.0), 60.0]])
    checkpointed = jax.jit(jax.grad(lambda t: loss(t, 0), has_aux=True))
    single = np.stack([np.asarray(checkpointed(t)[0]) for t in thetas])
    fn = jax.jit(jax.vmap(jax.grad(lambda t: loss(t, kept), has_aux=True)))
    batch, rebuilds = fn(thetas)
    assert np.all(np.sum(np.asarray(rebuilds)[:, -3:], axis=1) > 1)  # in the kept steps
    assert np.all(np.abs(single) > 0) and not np.allclose(single[0], single[1])
    np.testing.assert_allclose(np.asarray(batch), single, rtol=1e-4)
    size = fn._cache_size()
    fn(thetas + jnp.asarray([0.01, 5.0]))
    assert fn._cache_size() == size
