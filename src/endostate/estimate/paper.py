"""The paper's estimator, the baseline the filter must beat (DESIGN 3, last paragraph).

Sample by sample, from delta and F_cell alone: theta = delta / R_ring (b = 0),
F_est = (F_cell - F_int(delta)) / G, clipped at 0 (a contact force cannot pull),
joints from the free-shape arms with the paper's Psi = 1/(N-1), tip pose from the
chain. No uncertainty: the paper gives none.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from endostate.params import EndoscopeParams, uniform_psi
from endostate.physics.kinematics import tip_pose
from endostate.physics.mechanics import forced_joints, static_force_estimate_n, total_angle_rad


class PaperEstimate(NamedTuple):
    """Per-sample point estimates. q_rad (T, N); force_n (T,) N; tip (T, 3): x mm, y mm, theta rad."""

    q_rad: Array
    force_n: Array
    tip: Array


@jax.jit
def paper_estimate(delta_mm: Array, fcell_n: Array, params: EndoscopeParams) -> PaperEstimate:
    """Run the paper's estimator over a log. delta_mm, fcell_n: (T,) -> PaperEstimate."""
    params = params._replace(psi=uniform_psi(params.stiffness_nmm_per_rad.shape[-1]))
    theta = total_angle_rad(delta_mm, 0.0, params.ring_radius_mm)
    force = jnp.maximum(static_force_estimate_n(fcell_n, delta_mm, params), 0.0)
    q = jax.vmap(lambda th, f: forced_joints(th, f, params, self_consistent=False))(theta, force)
    return PaperEstimate(q_rad=q, force_n=force, tip=tip_pose(q, params.link_length_mm))
