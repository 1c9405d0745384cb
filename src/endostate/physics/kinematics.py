"""Kinematics of the bending section (DESIGN 3.1 and 3.3). Pure JAX.

Frame {O}: origin at the base B, +Y along the base tangent, +X toward the bend;
positive angles turn from +Y toward +X. Lengths in mm, angles in rad.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array


def link_directions(q_rad: Array) -> Array:
    """phi_k = q_1 + ... + q_k. q_rad: (..., N) -> (..., N) rad."""
    return jnp.cumsum(q_rad, axis=-1)


def chain_points(q_rad: Array, link_length_mm: Array) -> Array:
    """Joint positions p_0..p_N of the chain (DESIGN 3.1).

    q_rad: (..., N) joint angles. Returns (..., N + 1, 2) points (x, y) in mm,
    p_0 = 0 at the base, p_N the tip E.
    """
    phi = link_directions(q_rad)
    steps = link_length_mm * jnp.stack([jnp.sin(phi), jnp.cos(phi)], axis=-1)
    zero = jnp.zeros(steps.shape[:-2] + (1, 2), steps.dtype)
    return jnp.concatenate([zero, jnp.cumsum(steps, axis=-2)], axis=-2)


def tip_pose(q_rad: Array, link_length_mm: Array) -> Array:
    """Tip pose (x_E mm, y_E mm, theta rad). q_rad: (..., N) -> (..., 3)."""
    tip = chain_points(q_rad, link_length_mm)[..., -1, :]
    return jnp.concatenate([tip, jnp.sum(q_rad, axis=-1, keepdims=True)], axis=-1)


def arc_tip(theta_rad: Array, length_mm: Array) -> Array:
    """Tip of a circular arc of length L bent by theta (DESIGN 3.3, Eq. 3).

    X = (L/theta)(1 - cos theta), Y = (L/theta) sin theta, with the limits
    X = 0, Y = L at theta = 0 (a series near zero keeps it smooth and
    differentiable). theta_rad: (...) -> (..., 2) mm.
    """
    theta = jnp.asarray(theta_rad)
    small = jnp.abs(theta) < 1e-4
    safe = jnp.where(small, 1.0, theta)
    t2 = theta * theta
    x = jnp.where(small, length_mm * (theta / 2 - theta * t2 / 24),
                  length_mm * (1 - jnp.cos(safe)) / safe)
    y = jnp.where(small, length_mm * (1 - t2 / 6), length_mm * jnp.sin(safe) / safe)
    return jnp.stack([x, y], axis=-1)


def tip_tangent(theta_rad: Array) -> Array:
    """Unit tangent t = (sin theta, cos theta) at the tip. (...) -> (..., 2)."""
    return jnp.stack([jnp.sin(theta_rad), jnp.cos(theta_rad)], axis=-1)


def tip_normal(theta_rad: Array) -> Array:
    """Direction of the contact force, n = (-cos theta, sin theta).

    Perpendicular to the tip tangent, on the side that unbends the section
    (DESIGN 3.4: the workpiece pushes the tip back against the bend).
    """
    return jnp.stack([-jnp.cos(theta_rad), jnp.sin(theta_rad)], axis=-1)
