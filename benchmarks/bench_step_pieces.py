"""Where a UKF step's time goes: isolated pieces of the endoscope filter, each a
``lax.scan`` over a log's samples, steady state, per sample (issue 11/12).

    PYTHONPATH=TREE/src taskset -c 0 python benchmarks/bench_step_pieces.py LOG [--reps 3]

Runs on whichever endostate is on PYTHONPATH (the old tree: ``git archive main src
| tar -x -C /tmp/old``). Prints:

1. the filter scan (store_predicted False / True) and the smoother, per sample;
2. pieces on the filtered states of the log: the Cholesky, the square root with its
   repair branch, the sigma points, a predict, a load-cell and a camera update (as if
   every sample had one, so per update), a camera update with nothing observed,
   process_Q, camera_h at one point, camera_R;
3. the camera model's sigma points through camera_h: the tree's camera_h against one
   built on ``mechanics.forced_joints`` (15 iterations, the pre-2026-12-17 model),
   per fix, with their largest difference;
4. Cholesky variants at n = 18 (the old left-looking column loop, written out here,
   a fused multiply-reduce loop, blocks of 2-18 columns) and solves with 18
   right-hand sides (the old row-by-row Cholesky solve written out here, the tree's
   ``cho_solve_lower``, ``(Li' (Li B))`` with the tree's ``inv_lower`` if it has one),
   on 20,000 random SPD matrices (condition number about 1e9).
"""
from __future__ import annotations

import argparse

import numpy as np

import endostate  # noqa: F401  (float64)
import jax
import jax.numpy as jnp
from jax import lax

from endostate.estimate import endoscope as E
from endostate.estimate import ukf as U
from endostate.io import read_log
from endostate.params import load_model
from endostate.physics.mechanics import forced_joints, total_angle_rad

from bench_step import best  # the timing loop both scripts use (a sibling script)


def chol_old(A):
    # the left-looking column loop of cholesky_lower before 2026-12-17
    n = A.shape[-1]
    rows = jnp.arange(n)
    cols = []
    for j in range(n):
        v = A[:, j]
        if cols:
            Lp = jnp.stack(cols, axis=1)
            v = v - Lp @ Lp[j]
        ljj = jnp.sqrt(jnp.where(v[j] > 0, v[j], jnp.nan))
        cols.append(jnp.where(rows > j, v / ljj, jnp.where(rows == j, ljj, 0.0)))
    return jnp.stack(cols, axis=1)


def chol_fused(A):
    n = A.shape[-1]
    rows = jnp.arange(n)
    L = jnp.zeros_like(A)
    for j in range(n):
        v = A[:, j] - jnp.sum(L * L[j][None, :], axis=1)
        ljj = jnp.sqrt(jnp.where(v[j] > 0, v[j], jnp.nan))
        L = L.at[:, j].set(jnp.where(rows > j, v / ljj, jnp.where(rows == j, ljj, 0.0)))
    return L


def cho_solve_old(L, B):
    # the row-by-row forward and back substitution before 2026-12-17
    n = L.shape[-1]
    xs = []
    for j in range(n):
        r = B[j]
        if xs:
            r = r - L[j, :j] @ jnp.stack(xs)
        xs.append(r / L[j, j])
    Y = jnp.stack(xs)
    xs = [None] * n
    for j in range(n - 1, -1, -1):
        r = Y[j]
        if j < n - 1:
            r = r - L[j + 1:, j] @ jnp.stack(xs[j + 1:])
        xs[j] = r / L[j, j]
    return jnp.stack(xs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log")
    ap.add_argument("--reps", type=int, default=3)
    a = ap.parse_args()
    reps = a.reps
    params = E.model_params(load_model(None))
    inp = E.prepare_inputs(read_log(a.log), params).inputs
    ss = E.state_space(params)
    sp = ss.sigma_params
    T = int(inp.dt.shape[0])
    ys = [np.asarray(y) for y in inp.ys]
    n_lc = int(np.sum(np.isfinite(ys[0]).any(1)))
    n_cam = int(np.sum(np.isfinite(ys[1]).any(1)))
    print(f"T={T} n={int(ss.init_mean.shape[0])} load-cell windows={n_lc} camera fixes={n_cam}")

    def filt(store):
        return U.ukf_filter(ss.process, ss.measurements, ss.init_mean, ss.init_cov, inp, params,
                            sp, store_predicted=store)
    print(f"1. filter scan, store_predicted=False  {best(lambda: filt(False), reps) / T * 1e6:8.2f} us/sample")
    print(f"   filter scan, store_predicted=True   {best(lambda: filt(True), reps) / T * 1e6:8.2f} us/sample")
    out = filt(True)
    t = best(lambda: U.ukf_smoother(ss.process, out, inp, params, sp), reps)
    print(f"   smoother                            {t / T * 1e6:8.2f} us/sample")

    fm, fc, u, dt = out.filtered_means, out.filtered_covs, inp.u, inp.dt

    def piece(body):
        @jax.jit
        def run(fm, fc, u, dt):
            def step(c, xs):
                r = body(*xs)
                return c + 0.0 * jnp.sum(jax.tree_util.tree_leaves(r)[0]), None
            return lax.scan(step, 0.0, (fm, fc, u, dt))[0]
        return lambda: run(fm, fc, u, dt)
    pieces = {
        "cholesky_lower": lambda m, P, uk, d: U.cholesky_lower(P),
        "safe_sqrt": lambda m, P, uk, d: U.safe_sqrt(P)[0],
        "sigma_points": lambda m, P, uk, d: U.sigma_points(m, P, sp)[0],
        "ukf_predict": lambda m, P, uk, d: U.ukf_predict(m, P, uk, d, ss.process, params, sp)[1],
        "load-cell update (per window)": lambda m, P, uk, d: U.ukf_update(
            m, P, jnp.ones(1) * 0.5, None, uk, ss.measurements[0], params, sp).cov,
        "camera update (per fix)": lambda m, P, uk, d: U.ukf_update(
            m, P, jnp.array([50.0, 20.0, 100.0]), None, uk, ss.measurements[1], params, sp).cov,
        "camera update, nothing observed": lambda m, P, uk, d: U.ukf_update(
            m, P, jnp.full(3, jnp.nan), None, uk, ss.measurements[1], params, sp).cov,
        "process_Q": lambda m, P, uk, d: E.process_Q(m, uk, d, params),
        "camera_h, one point": lambda m, P, uk, d: E.camera_h(m, uk, params),
        "camera_R (per fix)": lambda m, P, uk, d: E.camera_R(m, uk, params),
    }
    print("2. pieces, per sample of a scan over the log's filtered states")
    for k, b in pieces.items():
        print(f"   {k:36s} {best(piece(b), reps) / T * 1e6:8.2f} us")

    cam = np.flatnonzero(np.isfinite(ys[1]).any(1))
    fmc, fcc = fm[cam], fc[cam]
    uc = jax.tree_util.tree_map(lambda x: x[cam], u)

    def h_forced(x, uk, p):
        e = p.endoscope
        n_links = e.stiffness_nmm_per_rad.shape[-1]
        ip = E.N_EXTRA + n_links
        theta = total_angle_rad(uk.delta_mm, x[E.I_SLACK], e.ring_radius_mm)
        scope = e._replace(stiffness_nmm_per_rad=e.stiffness_nmm_per_rad * jnp.exp(-x[E.I_C:ip]))
        q = forced_joints(theta, E.force_n(x), scope, True, E.FIXED_POINT_ITERATIONS)
        return E._pose(q, p) + E.pose_discrepancy(E.force_n(x), x[ip:ip + E.N_POSE], p)

    def pts_h(h):
        @jax.jit
        def run(fm, fc, u):
            def step(c, xs):
                m, P, uk = xs
                pts = U.sigma_points(m, P, sp)[0]
                return c, jax.vmap(h, in_axes=(0, None, None))(pts, uk, params)
            return lax.scan(step, 0.0, (fm, fc, u))[1]
        return run
    r_tree, r_forced = pts_h(E.camera_h), pts_h(h_forced)
    t_tree = best(lambda: r_tree(fmc, fcc, uc), reps)
    t_forced = best(lambda: r_forced(fmc, fcc, uc), reps)
    d = float(jnp.max(jnp.abs(r_tree(fmc, fcc, uc) - r_forced(fmc, fcc, uc))))
    print(f"3. sigma points + camera_h, per fix: forced_joints {t_forced / len(cam) * 1e6:.1f} us, "
          f"this tree's camera_h {t_tree / len(cam) * 1e6:.1f} us; max |difference| {d:.2e}")

    rng = np.random.default_rng(0)
    n, Tm = 18, 20000
    A = rng.normal(size=(Tm, n, n)) * np.logspace(-3, 1, n)[None, :, None]
    P = np.einsum("tij,tkj->tik", A, A) / n + np.diag(np.logspace(-8, 0, n))
    Pj = jnp.asarray(P)
    ref = np.linalg.cholesky(P[:200])
    print(f"4. n = 18, median condition number {np.median(np.linalg.cond(P[:200])):.1e}")
    variants = {"old left-looking loop": chol_old, "fused multiply-reduce": chol_fused}
    variants.update({f"blocks of {b}": (lambda b: lambda M: U.cholesky_lower(M, block=b))(b)
                     for b in (2, 3, 6, 9, 18)})
    variants["this tree's cholesky_lower"] = U.cholesky_lower
    for k, f in variants.items():
        run = jax.jit(lambda M, f=f: lax.scan(lambda c, p: (c, f(p)), 0.0, M)[1])
        t = best(lambda: run(Pj), reps)
        err = np.max(np.abs(np.asarray(run(Pj)[:200]) - ref))
        print(f"   Cholesky, {k:28s} {t / Tm * 1e6:7.2f} us  max |L - LAPACK's| {err:.1e}")
    Lj = jnp.asarray(np.linalg.cholesky(P))
    B = jnp.asarray(rng.normal(size=(Tm, n, n)))
    refx = np.linalg.solve(P[:200], np.asarray(B[:200]))
    solves = {"old row-by-row cho_solve": cho_solve_old, "this tree's cho_solve_lower": U.cho_solve_lower}
    if hasattr(U, "inv_lower"):
        solves["Li' (Li B), Li = inv_lower(L)"] = lambda L, X: (lambda Li: Li.T @ (Li @ X))(U.inv_lower(L))
    for k, f in solves.items():
        run = jax.jit(lambda L, X, f=f: lax.scan(lambda c, x: (c, f(*x)), 0.0, (L, X))[1])
        t = best(lambda: run(Lj, B), reps)
        err = np.max(np.abs(np.asarray(run(Lj, B)[:200]) - refx)
                     / np.max(np.abs(refx), axis=(1, 2), keepdims=True))
        print(f"   solve, 18 right-hand sides, {k:30s} {t / Tm * 1e6:7.2f} us  "
              f"max relative difference to LAPACK's {err:.1e}")


if __name__ == "__main__":
    main()
