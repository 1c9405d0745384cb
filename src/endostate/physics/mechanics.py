"""Bending-section mechanics (DESIGN 3.2-3.5). Pure JAX, jit/vmap/grad-friendly.

Units: mm, N, N*mm, rad. Shapes: N joints; functions act on one sample and are
vmapped over logs by the callers.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from endostate.params import EndoscopeParams
from endostate.physics import trig
from endostate.physics.kinematics import chain_points, tip_tangent

#: Fixed-point iterations and relaxation for self-consistent arms. With the
#: default relaxation the iteration contracts for F in [0, 5] N over bends of
#: 90-150 deg (tests/test_mechanics.py checks the residual).
SELF_CONSISTENT_ITERATIONS = 60
SELF_CONSISTENT_RELAXATION = 0.6


def total_angle_rad(delta_mm: Array, slack_mm: Array, ring_radius_mm: Array) -> Array:
    """Locked-cable total bend theta = (delta - b) / R_ring (DESIGN 3.2), rad."""
    return (delta_mm - slack_mm) / ring_radius_mm


def cable_displacement_mm(theta_rad: Array, slack_mm: Array, ring_radius_mm: Array) -> Array:
    """Inverse of :func:`total_angle_rad`: delta = R_ring theta + b, mm."""
    return ring_radius_mm * theta_rad + slack_mm


def moment_arms_mm(q_rad: Array, link_length_mm: Array) -> Array:
    """Moment arm of each joint about the tip force, d_i = (E - p_(i-1)) . t (DESIGN 3.4).

    q_rad: (N,) -> (N,) mm. The force is perpendicular to the tip tangent t.
    """
    points = chain_points(q_rad, link_length_mm)
    t = tip_tangent(jnp.sum(q_rad, axis=-1))
    return jnp.sum((points[..., -1:, :] - points[..., :-1, :]) * t[..., None, :], axis=-1)


def redistribute(dtheta_rad: Array, psi: Array) -> Array:
    """Locked-cable redistribution dtheta'_i = dtheta_i - sum_(j != i) Psi_ij dtheta_j (Eq. 4-5).

    dtheta_rad: (N,); psi: (N, N) (its diagonal is ignored). With each
    off-diagonal column of Psi summing to 1 the result sums to zero.
    """
    off = psi * (1.0 - jnp.eye(psi.shape[-1], dtype=psi.dtype))
    return dtheta_rad - off @ dtheta_rad


def _forced_from_arms(theta_rad: Array, force_n: Array, arms_mm: Array,
                      params: EndoscopeParams) -> Array:
    n = params.stiffness_nmm_per_rad.shape[-1]
    dtheta = force_n * arms_mm / params.stiffness_nmm_per_rad
    return theta_rad / n - redistribute(dtheta, params.psi)


def free_joints(theta_rad: Array, n_links: int) -> Array:
    """Joint angles with no external force: every joint takes theta/N. () -> (N,)."""
    return jnp.full((n_links,), 1.0, dtype=jnp.result_type(theta_rad, float)) * theta_rad / n_links


def forced_joints(theta_rad: Array, force_n: Array, params: EndoscopeParams,
                  self_consistent: bool = False,
                  iterations: int = SELF_CONSISTENT_ITERATIONS,
                  relaxation: float = SELF_CONSISTENT_RELAXATION) -> Array:
    """Joint angles q (N,) rad for total bend theta (rad) and tip force F (N) (DESIGN 3.4).

    ``self_consistent=False`` takes the arms from the free shape (the paper);
    ``True`` iterates the arms on the deflected shape (relaxed fixed point,
    fixed iteration count so it stays jit- and grad-friendly). sum(q) = theta
    in both cases.
    """
    n = params.stiffness_nmm_per_rad.shape[-1]
    q_free = free_joints(theta_rad, n)
    q = _forced_from_arms(theta_rad, force_n, moment_arms_mm(q_free, params.link_length_mm), params)
    if not self_consistent:
        return q

    def body(_, q):
        target = _forced_from_arms(theta_rad, force_n, moment_arms_mm(q, params.link_length_mm), params)
        return (1.0 - relaxation) * q + relaxation * target

    return jax.lax.fori_loop(0, iterations, body, q)


def self_consistency_residual(q_rad: Array, theta_rad: Array, force_n: Array,
                              params: EndoscopeParams) -> Array:
    """Max |q - forced(q's own arms)| in rad: zero at the self-consistent solution."""
    target = _forced_from_arms(theta_rad, force_n, moment_arms_mm(q_rad, params.link_length_mm), params)
    return jnp.max(jnp.abs(q_rad - target))


def intrinsic_force_n(delta_mm: Array, params: EndoscopeParams) -> Array:
    """Intrinsic cable force F_int(delta) = a1 delta + a0 (DESIGN 3.5), N."""
    return params.intrinsic_slope_n_per_mm * delta_mm + params.intrinsic_offset_n


def loadcell_force_n(delta_mm: Array, force_n: Array, params: EndoscopeParams) -> Array:
    """Noise-free load-cell reading F_cell = F_int(delta) + G F (Eq. 9), N."""
    return intrinsic_force_n(delta_mm, params) + params.force_gain * force_n


def static_force_estimate_n(fcell_n: Array, delta_mm: Array, params: EndoscopeParams) -> Array:
    """The paper's static force estimate F_est = (F_cell - F_int(delta)) / G, N."""
    return (fcell_n - intrinsic_force_n(delta_mm, params)) / params.force_gain


def _cumsum_matrix(n: int, dtype) -> Array:
    """U (n, n) upper triangular ones: x @ U = cumsum(x) along the last axis (a
    small matmul; cheaper on XLA CPU than a cumsum under vmap and scan)."""
    return jnp.asarray(np.triu(np.ones((n, n))), dtype)


def _times(x: Array, m: Array) -> Array:
    """x @ m for x (..., n) and a small constant m (n, k), as a multiply and a sum
    over n, which XLA CPU fuses with the elementwise work around it where a dot
    is a kernel call of its own: faster for a few rows (the camera's chain at 37
    sigma points), slower for thousands (docs/decisions.md, "The camera chain's
    products fused")."""
    return jnp.sum(x[..., :, None] * m, axis=-2)


def relaxed_joints(theta_rad: Array, load_rad_per_mm: Array, link_length_mm: Array,
                   psi: Array, iterations: int,
                   relaxation: float = SELF_CONSISTENT_RELAXATION,
                   fuse_products: bool = False) -> Array:
    """:func:`forced_joints` with ``self_consistent=True``, in the residual form.

    The same start (the arms of the free shape) and the same ``iterations``
    relaxed steps q <- (1 - w) q + w target(q), with target(q) = theta/N -
    redistribute(load * d(q)) and the arms d_i = L sum_(k >= i) cos(theta -
    phi_k) of :func:`equilibrium_residual` (one cos per link, no chain points;
    equal to :func:`moment_arms_mm` at every iterate, because every iterate
    keeps sum(q) = theta). So it returns forced_joints' iterate up to rounding
    (tests/test_mechanics.py, tests/test_endoscope.py), at a fraction of the
    cost. theta_rad (...), load_rad_per_mm (..., N) = F / K_i, psi (N, N).
    Returns (..., N) rad. fuse_products: the three small products of an
    iteration by :func:`_times` instead of dots (the same numbers up to
    rounding): faster for a few rows (one chain under the camera's vmap over
    sigma points), slower for thousands (the world's whole log).
    """
    n = load_rad_per_mm.shape[-1]
    dtype = jnp.result_type(theta_rad, load_rad_per_mm, float)
    theta = jnp.asarray(theta_rad, dtype)[..., None]
    red = _redistribution_matrix(psi)
    times = _times if fuse_products else jnp.matmul

    def target(q):
        arms = equilibrium_arms_mm(q, theta[..., 0], link_length_mm, fuse_products)
        return theta / n - times(load_rad_per_mm * arms, red)

    q = target(jnp.broadcast_to(theta / n, load_rad_per_mm.shape))
    w = relaxation
    return jax.lax.fori_loop(0, iterations, lambda _, q: (1.0 - w) * q + w * target(q), q)


def _redistribution_matrix(psi: Array) -> Array:
    """(I - off-diagonal Psi)': x @ it = redistribute(x) (Eq. 4-5)."""
    eye = jnp.eye(psi.shape[-1], dtype=psi.dtype)
    return (eye - psi * (1.0 - eye)).T


def equilibrium_arms_mm(q_rad: Array, theta_rad: Array, link_length_mm: Array,
                        fuse_products: bool = False) -> Array:
    """The self-consistent moment arms d_i = L sum_(k >= i) cos(theta - phi_k), mm.

    q_rad (..., N), theta_rad (...) -> (..., N); equal to :func:`moment_arms_mm`
    wherever sum(q) = theta. The prefix and suffix sums are products with a
    triangle of ones (one GEMM over the batch, cheaper on XLA CPU than cumsum;
    fuse_products: by :func:`_times`, for a few rows) and the cosine is
    :func:`endostate.physics.trig.cos` (docs/decisions.md, "Fast sine and cosine")."""
    up = _cumsum_matrix(q_rad.shape[-1], q_rad.dtype)
    times = _times if fuse_products else jnp.matmul
    return link_length_mm * times(trig.cos(theta_rad[..., None] - times(q_rad, up)), up.T)


def equilibrium_residual(q_rad: Array, theta_rad: Array, load_rad_per_mm: Array,
                         link_length_mm: Array, psi: Array, arms_mm: Array | None = None) -> Array:
    """Residual r(q) = q - theta/N + redistribute(load * d(q)) of the self-consistent arms.

    Batched over leading dimensions. q_rad (..., N) rad, theta_rad (...) the
    total bend, load_rad_per_mm (..., N) = F / K_i (rad per mm of arm),
    psi (N, N). The arms are d_i = L sum_(k >= i) cos(theta - phi_k) (the tip
    tangent taken at theta, which is sum(q) at every iterate that keeps the
    sum, so r = 0 at exactly :func:`forced_joints`' fixed point); those of
    :func:`relaxed_joints`. arms_mm: :func:`equilibrium_arms_mm` at (q, theta)
    if already known. Returns (..., N) rad.
    """
    if arms_mm is None:
        arms_mm = equilibrium_arms_mm(q_rad, theta_rad, link_length_mm)
    return (q_rad - theta_rad[..., None] / q_rad.shape[-1]
            + (load_rad_per_mm * arms_mm) @ _redistribution_matrix(psi))


def equilibrium_jacobian(q_rad: Array, theta_rad: Array, load_rad_per_mm: Array,
                         link_length_mm: Array, psi: Array) -> Array:
    """d r / d q of :func:`equilibrium_residual`, (..., N, N).

    d d_i / d q_j = L sum_(k >= max(i, j)) sin(theta - phi_k) (closed form).
    """
    n = q_rad.shape[-1]
    phi = jnp.cumsum(q_rad, axis=-1)
    tail = link_length_mm * jnp.flip(jnp.cumsum(jnp.flip(trig.sin(theta_rad[..., None] - phi), -1),
                                                axis=-1), -1)
    i = np.arange(n)
    a = load_rad_per_mm[..., :, None] * tail[..., np.maximum(i[:, None], i[None, :])]
    off = psi * (1.0 - jnp.eye(n, dtype=psi.dtype))
    return jnp.eye(n, dtype=a.dtype) + a - jnp.einsum("ij,...jk->...ik", off, a)
