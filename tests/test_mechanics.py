"""Bending-section mechanics and kinematics (DESIGN 3), checked as properties."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from endostate.physics import kinematics as kin
from endostate.physics import mechanics as mech

THETA = st.floats(np.deg2rad(90), np.deg2rad(150))
FORCE = st.floats(0.0, 5.0)
SETTINGS = settings(max_examples=40, deadline=None)


@SETTINGS
@given(theta=st.floats(-3.0, 3.0), self_consistent=st.booleans())
def test_zero_force_gives_equal_joints(model, theta, self_consistent):
    q = mech.forced_joints(theta, 0.0, model.endoscope, self_consistent=self_consistent)
    np.testing.assert_allclose(q, np.full(10, theta / 10), atol=1e-14)


@st.composite
def psi_matrices(draw, n=10):
    raw = np.array(draw(st.lists(st.floats(0.01, 1.0), min_size=n * n, max_size=n * n)))
    psi = raw.reshape(n, n) * (1 - np.eye(n))
    return psi / psi.sum(axis=0, keepdims=True)  # each off-diagonal column sums to 1


@SETTINGS
@given(theta=THETA, force=FORCE, psi=psi_matrices(), self_consistent=st.booleans())
def test_joint_sum_equals_total_angle_for_any_force_and_psi(model, theta, force, psi,
                                                            self_consistent):
    params = model.endoscope._replace(psi=jnp.asarray(psi))
    q = mech.forced_joints(theta, force, params, self_consistent=self_consistent)
    assert float(jnp.sum(q)) == pytest.approx(theta, abs=1e-12)


def test_free_chain_tip_approaches_arc_as_one_over_n():
    length_mm, theta = 82.0, np.deg2rad(120)
    arc = np.asarray(kin.arc_tip(theta, length_mm))
    errors = []
    for n in (10, 20, 40, 80, 160):
        q = mech.free_joints(theta, n)
        tip = np.asarray(kin.tip_pose(q, length_mm / n))[:2]
        errors.append(np.linalg.norm(tip - arc))
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    # First-order convergence: halving the link length halves the error.
    np.testing.assert_allclose(ratios, 2.0, rtol=0.05)
    assert errors[-1] < 0.5


def test_arc_limits_at_zero_bend():
    np.testing.assert_allclose(kin.arc_tip(0.0, 82.0), [0.0, 82.0], atol=1e-12)
    np.testing.assert_allclose(kin.arc_tip(1e-6, 82.0), kin.arc_tip(0.0, 82.0), atol=1e-4)
    g = jax.grad(lambda t: kin.arc_tip(t, 82.0)[0])(0.0)
    assert float(g) == pytest.approx(41.0)  # dX/dtheta = L/2 at theta = 0


@SETTINGS
@given(delta=st.floats(5.0, 20.0), force=FORCE)
def test_loadcell_model_and_paper_estimate_invert_each_other(model, delta, force):
    p = model.endoscope
    fcell = mech.loadcell_force_n(delta, force, p)
    assert float(mech.static_force_estimate_n(fcell, delta, p)) == pytest.approx(force, abs=1e-12)


@SETTINGS
@given(theta=THETA, force=st.floats(0.05, 5.0), self_consistent=st.booleans())
def test_positive_force_moves_tip_along_force_and_bends_distal_joint(model, theta, force,
                                                                     self_consistent):
    p = model.endoscope
    q0 = mech.forced_joints(theta, 0.0, p)
    q = mech.forced_joints(theta, force, p, self_consistent=self_consistent)
    move = kin.tip_pose(q, p.link_length_mm)[:2] - kin.tip_pose(q0, p.link_length_mm)[:2]
    normal = kin.tip_normal(theta)
    assert float(jnp.dot(move, normal)) > 0.0  # positive work by the contact force
    assert float(q[-1]) > float(q0[-1])  # distal joint bends further


def test_self_consistent_arms_converge_over_force_and_bend_range(model):
    p = model.endoscope
    thetas = jnp.deg2rad(jnp.linspace(90.0, 150.0, 13))
    forces = jnp.linspace(0.0, 5.0, 11)
    th, f = [a.ravel() for a in jnp.meshgrid(thetas, forces)]
    q = jax.vmap(lambda t, F: mech.forced_joints(t, F, p, self_consistent=True))(th, f)
    residual = jax.vmap(lambda qq, t, F: mech.self_consistency_residual(qq, t, F, p))(q, th, f)
    assert float(jnp.max(residual)) < 1e-10
    # and the deflected arms really differ from the free-shape ones at high force
    q_free = mech.forced_joints(thetas[0], 5.0, p, self_consistent=False)
    q_sc = mech.forced_joints(thetas[0], 5.0, p, self_consistent=True)
    assert float(jnp.max(jnp.abs(q_sc - q_free))) > 1e-3


def test_moment_arms_of_straight_and_bent_chains(model):
    p = model.endoscope
    straight = mech.moment_arms_mm(jnp.zeros(10), p.link_length_mm)
    np.testing.assert_allclose(straight, 8.2 * np.arange(10, 0, -1), rtol=1e-12)
    arms = np.asarray(mech.moment_arms_mm(mech.free_joints(np.pi / 2, 10), p.link_length_mm))
    assert np.all(np.diff(arms) < 0) and arms[-1] > 0


def test_cable_angle_round_trip(model):
    p = model.endoscope
    theta = mech.total_angle_rad(12.0, 0.3, p.ring_radius_mm)
    assert float(mech.cable_displacement_mm(theta, 0.3, p.ring_radius_mm)) == pytest.approx(12.0)


def test_mechanics_is_jit_vmap_and_grad_friendly(model):
    p = model.endoscope
    f = jax.jit(jax.vmap(lambda t, F: kin.tip_pose(mech.forced_joints(t, F, p, True),
                                                   p.link_length_mm)))
    out = f(jnp.array([1.7, 2.0]), jnp.array([1.0, 3.0]))
    assert out.shape == (2, 3) and bool(jnp.all(jnp.isfinite(out)))
    g = jax.grad(lambda F: kin.tip_pose(mech.forced_joints(2.0, F, p, True), p.link_length_mm)[0])(2.0)
    assert np.isfinite(float(g)) and float(g) != 0.0


def test_equilibrium_residual_vanishes_at_the_fixed_point_and_jacobian_is_exact(model):
    # r(q) of the chain solve is zero exactly at forced_joints' self-consistent
    # solution, and the closed-form Jacobian equals forward-mode differentiation
    p = model.endoscope
    soft = p._replace(stiffness_nmm_per_rad=p.stiffness_nmm_per_rad * 0.7
                      * (1 + 0.15 * jnp.array([1.0, -1.0] * 5)))
    for theta, force in ((np.deg2rad(80.0), 0.0), (np.deg2rad(160.0), 7.0)):
        load = force / soft.stiffness_nmm_per_rad
        q = mech.forced_joints(theta, force, soft, True, 300)
        r = mech.equilibrium_residual(q, jnp.asarray(theta), load, p.link_length_mm, p.psi)
        assert float(jnp.max(jnp.abs(r))) < 1e-12
        q1 = q + 0.05 * jnp.sin(jnp.arange(10.0))
        J = mech.equilibrium_jacobian(q1, jnp.asarray(theta), load, p.link_length_mm, p.psi)
        Jad = jax.jacfwd(lambda x: mech.equilibrium_residual(x, jnp.asarray(theta), load,
                                                             p.link_length_mm, p.psi))(q1)
        np.testing.assert_allclose(J, Jad, atol=1e-12)


_relaxed = jax.jit(lambda th, load, length, psi, fuse: mech.relaxed_joints(
    th, load, length, psi, 15, fuse_products=fuse), static_argnums=4)


@settings(max_examples=15, deadline=None)
@given(theta=THETA, force=FORCE, psi=psi_matrices())
def test_relaxed_joints_fused_products_equal_the_dots(model, theta, force, psi):
    """fuse_products changes how the three products of an iteration are computed
    (a multiply and a sum instead of a dot), not what: the same joints up to
    rounding of 15 iterations of 10-term sums (bound 1e-12 rad; ~1e-15 measured)."""
    e = model.endoscope
    th = jnp.asarray([theta, 0.9 * theta])
    load = jnp.outer(jnp.asarray([force, 0.5 * force]), 1.0 / e.stiffness_nmm_per_rad)
    args = (th, load, e.link_length_mm, jnp.asarray(psi))
    q_dot, q_fused = _relaxed(*args, False), _relaxed(*args, True)
    np.testing.assert_allclose(np.asarray(q_fused), np.asarray(q_dot), rtol=0, atol=1e-12)
