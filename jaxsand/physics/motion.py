"""Time integration: symplectic Euler for free particles, rigid-body motion for sand clusters."""

from __future__ import annotations

import jax.numpy as jnp

from ..core.context import Context, stage
from ..core.params import Config, Params
from .sand.rigid import rigid_body_motion


def symplectic_euler(x, v, a, dt):
    """v ← v + Δt a,  x ← x + Δt v (semi-implicit Euler). [C, d] each."""
    v = v + dt * a
    return x + dt * v, v


def integrate(x, v, mass, acc, dt, dim: int, rigid=None):
    """Advance every particle by one step: x, v, acc [C, d], mass [C] -> (x, v).

    Free particles take ``symplectic_euler``. ``rigid`` = (weight [C], mask [C], labels [C]) of
    the sand stage (``stage.SandForces``) moves the masked particles with their clusters
    (``rigid.rigid_body_motion``, eqs. 12–18, with the total force F_i = m_i a_i on each member);
    with a smooth yield a member's result is blended, v = v_flow + w (v_rigid − v_flow) (likewise
    x). The blend jumps by (v_rigid − v_flow)/2 where w crosses 0.5 (membership is a discrete
    decision), so a finite-difference check of a rollout needs steps small enough not to cross it.
    """
    x_flow, v_flow = symplectic_euler(x, v, acc, dt)
    if rigid is None:
        return x_flow, v_flow
    weight, mask, labels = rigid
    body = rigid_body_motion(x, v, mass, mass[:, None] * acc, labels, mask, dt, dim)
    wr = jnp.where(mask, weight, 0.0)[:, None]
    return x_flow + wr * (body.x - x_flow), v_flow + wr * (body.v - v_flow)


def gravity_vector(params: Params, cfg: Config) -> jnp.ndarray:
    """[d] gravity, along −y in 2D and −z in 3D."""
    g = jnp.asarray(params.gravity)
    return jnp.zeros(cfg.dim, g.dtype).at[cfg.dim - 1].set(-g)


@stage("body_forces")
def body_forces_stage(ctx: Context):
    """ctx.acc += g − ζ v on every alive particle (gravity and the settling damping)."""
    s = ctx.state
    acc = ctx.acc + jnp.where(s.alive[:, None], gravity_vector(ctx.params, ctx.cfg), 0.0)
    return ctx._replace(acc=acc - ctx.params.damping * s.v), None


@stage("integrate")
def integrate_stage(ctx: Context):
    """Move every particle by ctx.acc (``integrate``; rigid sand with its cluster)."""
    s = ctx.state
    x, v = integrate(s.x, s.v, s.mass, ctx.acc, ctx.cfg.dt, ctx.cfg.dim, ctx.rigid)
    return ctx._replace(state=s._replace(x=x, v=v)), None
