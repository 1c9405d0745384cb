"""A generic unscented Kalman filter and RTS smoother in pure JAX (DESIGN 4).

Knows nothing of endoscopes: a state-space model is a :class:`ProcessModel` and
one :class:`MeasurementModel` per sensor, plain callables over JAX arrays and a
parameter pytree ``params`` that is passed through untouched (so it can be
traced, vmapped or differentiated).

Model callables (all pure JAX, one state at a time; the filter vmaps them over
the sigma points)::

    f(x, u, dt, params) -> x'      state transition over dt seconds, x: (n,)
    Q(x, u, dt, params) -> (n, n)  additive process noise, evaluated once per
                                   step at the posterior mean x (may depend on
                                   dt, on the state and on the inputs)
    h(x, u, params)     -> y       measurement of one sensor, y: (m,)
    R(x, u, params)     -> (m, m)  additive measurement noise, evaluated at the
                                   mean the update starts from

``u`` is the per-step input pytree (any structure, or None).

Closed-form moments (optional, ``ProcessModel.moments``,
``MeasurementModel.moments``): where f or h is linear or quadratic in x, the
Gaussian moments it maps N(m, P) to have a closed form, and the model may give
them; the predict or that sensor's update then uses them instead of sigma points
(no square root: the cost of a step is a few small matmuls). The unscented
transform gives the same mean and cross covariance for such functions, and the
same covariance up to the fourth-moment terms it does not see.

Timeline (the same as filterpy's ``batch_filter``): ``init_mean, init_cov`` is
the belief just before the first sample; step k predicts over ``dt[k]`` with
``u[k]``, then updates with the sensors in the order of ``measurements``. Give
``dt[0] = 0`` (and an f with f(x, u, 0) = x, Q(0) = 0) when the initial belief is
at the first sample's time.

Sigma points (Merwe scaled, :class:`SigmaPointParams`): 2n+1 points, ordered
x, x + c L[:, 0..n-1], x - c L[:, 0..n-1] with c = sqrt(n + lambda), L the lower
Cholesky factor of P. That is filterpy's ``MerweScaledSigmaPoints`` ordering
(its upper factor's rows are our columns). Sigma points are regenerated from
the current mean and covariance before the predict and before every sensor's
update (so a second sensor sees the first one's posterior); filterpy 2.0 does
the same for the first update after predict.

Missing data: a measurement element is used where its mask is True and its
value is finite (NaN means missing). Masked rows and columns of the innovation
covariance S are replaced by the identity and the masked columns of the
cross-covariance by zeros, which is exactly the update with the observed
elements only, at fixed shapes and without Python branching on data. The
log-likelihood counts only observed elements.

Innovation gate (optional, per sensor): the normalised innovation squared of
the observed elements, NIS = v' S^-1 v, is compared to the chi-square quantile
at ``gate_prob`` with dof = number of observed elements; a sensor that fails
is not used in that step (no update, no log-likelihood term) and is reported
as ``SENSOR_GATED``. With ``gate_reopen = K`` the gate reopens after K
consecutive refusals of that sensor: its updates are then applied whatever
their NIS (``SENSOR_REOPENED``, ``HEALTH_GATE_REOPENED``) until one passes the
gate again, so a real, lasting change is followed after K refused updates
while a shorter fault cannot move the state (steps without an observation
leave the count as it is).

Numerical-safety policy (every step, no Python branching on data):

* covariances are symmetrised, (P + P') / 2, after every predict, update and
  smoothing step;
* the square root for sigma points is the Cholesky factor of P; if it is not
  finite, P + JITTER_REL * diag(d) is factored instead, with d = |diag P|
  floored at 1e-6 max|diag P| (scale-free, so mixed units are fine), by a
  modified Cholesky (Gill, Murray and Wright) of D^-1/2 (P + jitter) D^-1/2,
  D = diag(d): where the jitter is enough it is the plain factor -> flag
  ``HEALTH_JITTER``; where it is not, each pivot that is too small (below
  PIVOT_FLOOR_REL, or too small for the column below it) is raised -> flag
  ``HEALTH_MODIFIED_CHOLESKY``. The repaired P is the one the step uses; it
  is P plus a non-negative diagonal, so a repair only ever adds variance. The
  chain is a ``lax.cond`` on ``isfinite(cholesky(P))``: on one log only the
  Cholesky runs in the normal case; under ``vmap`` JAX evaluates both
  branches (select). It repairs a covariance that rounding made indefinite;
  it does not make a bad model good (a flag set on many steps means the model
  or its noise is wrong);
* a measurement element marked present but not finite is treated as missing
  -> ``HEALTH_NAN_MEASUREMENT``; a non-finite dt or input -> ``HEALTH_BAD_INPUT``;
* a gate rejection -> ``HEALTH_GATE_REJECTED``;
* if a predict would give a non-finite mean or covariance, the step keeps the
  previous posterior -> ``HEALTH_PREDICT_FAILED``; if an update would, it keeps
  the mean and covariance it started from and adds no log-likelihood ->
  ``HEALTH_UPDATE_FAILED`` (sensor status ``SENSOR_FAILED``). The filter thus
  never returns NaN silently: every fallback sets a bit in ``health``.

Linear algebra: Cholesky factors and triangular solves (no inverse, no
eigendecomposition) written in plain jnp ops (:func:`cholesky_lower`,
:func:`solve_lower`, :func:`cho_solve_lower`; n static steps each), not
LAPACK calls. jaxlib's CPU LAPACK kernels split a batch of matrices (a vmap)
into tasks on XLA's intra-op thread pool and block the pool thread they run
on until those tasks finish; two programs doing that at once (two Python
threads) can occupy every pool thread with waiting and hang for good. Plain
jnp ops compile into XLA's own loops and never wait on the pool, so every
function here is safe under vmap and from many threads. Measured on one log
(BENCHMARKS.md): the endoscope filter's scan about 15 % slower than with
LAPACK, the output transform faster (it no longer runs an eigh per sample).
The factor and the solves go by blocks of CHOLESKY_BLOCK columns (fused
multiply-reduce updates, the diagonal blocks' inverses all at once), which
shortens the chain of small sequential XLA operations that is their cost at
n ~ 18 (docs/decisions.md, "UKF step (issue 11/12)").

Smoother: the filter's predict of step k+1 already pushes the sigma points of
N(m_k, P_k) through f with u[k+1], dt[k+1], exactly what the RTS step at k
needs; with ``store_predicted=True`` it keeps their cross covariance C_k and
the square root's health bits, and :func:`ukf_smoother` uses them, so its
step is one Cholesky of the predicted covariance, one triangular inverse and
a few matmuls (``reuse_predict=False`` recomputes them, for a check).

Speed: one ``lax.scan`` over the log, no host sync inside; a sensor with no
observed element in a step is skipped by a ``lax.cond`` (on one log its sigma
points and solves are not computed; under ``vmap`` both branches run).
``ukf_filter`` is jitted with the model callables as static arguments: build
the models once and reuse them, or every new lambda compiles anew. On a CPU
a loop of single-log calls was faster than ``vmap`` over logs in our
measurements; keep ``vmap`` for accelerators.
"""

from __future__ import annotations

import math
from functools import partial
from typing import Any, Callable, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array, lax
from scipy.stats import chi2

__all__ = [
    "SigmaPointParams",
    "ProcessModel",
    "MeasurementModel",
    "UKFInputs",
    "UKFOutput",
    "UpdateResult",
    "SmootherOutput",
    "merwe_weights",
    "safe_sqrt",
    "cholesky_lower",
    "solve_lower",
    "solve_lower_t",
    "cho_solve_lower",
    "inv_lower",
    "sigma_points",
    "unscented_transform",
    "ukf_predict",
    "ukf_update",
    "ukf_filter",
    "ukf_step",
    "ukf_smoother",
    "describe_health",
    "HEALTH_JITTER",
    "HEALTH_MODIFIED_CHOLESKY",
    "HEALTH_NAN_MEASUREMENT",
    "HEALTH_GATE_REJECTED",
    "HEALTH_PREDICT_FAILED",
    "HEALTH_UPDATE_FAILED",
    "HEALTH_BAD_INPUT",
    "HEALTH_GATE_REOPENED",
    "SENSOR_MISSING",
    "SENSOR_USED",
    "SENSOR_GATED",
    "SENSOR_FAILED",
    "SENSOR_REOPENED",
]

# Health bit flags (int32, OR-ed over a step).
HEALTH_JITTER = 1           # Cholesky needed diagonal jitter
HEALTH_MODIFIED_CHOLESKY = 2  # jitter was not enough: pivots raised (modified Cholesky)
HEALTH_NAN_MEASUREMENT = 4  # a present-marked measurement element was not finite
HEALTH_GATE_REJECTED = 8    # a sensor failed its innovation gate
HEALTH_PREDICT_FAILED = 16  # predict was non-finite: previous posterior kept
HEALTH_UPDATE_FAILED = 32   # an update was non-finite: its prior kept
HEALTH_BAD_INPUT = 64       # dt or an input u was not finite
HEALTH_GATE_REOPENED = 128  # an update outside its gate applied: the gate had reopened
_HEALTH_NAMES = {
    HEALTH_JITTER: "jitter", HEALTH_MODIFIED_CHOLESKY: "modified_cholesky",
    HEALTH_NAN_MEASUREMENT: "nan_measurement", HEALTH_GATE_REJECTED: "gate_rejected",
    HEALTH_PREDICT_FAILED: "predict_failed", HEALTH_UPDATE_FAILED: "update_failed",
    HEALTH_BAD_INPUT: "bad_input", HEALTH_GATE_REOPENED: "gate_reopened",
}

# Per-sensor status codes (int8).
SENSOR_MISSING = 0  # no observed element this step
SENSOR_USED = 1     # update applied
SENSOR_GATED = 2    # rejected by the innovation gate
SENSOR_FAILED = 3   # update non-finite (e.g. S not positive definite): skipped
SENSOR_REOPENED = 4  # outside the gate but applied: the gate had reopened (gate_reopen)

JITTER_REL = 1e-9        # relative diagonal jitter of the repair
PIVOT_FLOOR_REL = 1e-10  # smallest pivot of the modified Cholesky, relative to |P_jj|
_TINY = 1e-300
_LOG_2PI = math.log(2.0 * math.pi)


class SigmaPointParams(NamedTuple):
    """Merwe scaled sigma points: lambda = alpha^2 (n + kappa) - n.

    The defaults alpha=1, beta=2, kappa=0 give lambda = 0, mean weights
    (0, 1/2n, ..., 1/2n) and a centre covariance weight of 2: all sane at n ~ 12.
    The textbook alpha=1e-3 gives n + lambda = 1.2e-5 at n = 12 and a centre
    mean weight of about -1e6, whose cancellation loses about six digits and
    can make covariances indefinite.
    """

    alpha: Any = 1.0
    beta: Any = 2.0
    kappa: Any = 0.0


class ProcessModel(NamedTuple):
    """f(x, u, dt, params) -> x' and Q(x, u, dt, params) -> (n, n); see module doc.

    moments: None, or moments(mean, cov, u, dt, params) -> (mean' (n,), cov'
    (n, n), cross (n, n)): the Gaussian moments of f(x) for x ~ N(mean, cov),
    without Q, and Cov(x, f(x)). Given (f linear or quadratic in x, where they
    have closed forms), the predict uses them instead of sigma points: no
    square root, and exact where the unscented transform is approximate.
    adjoint: None, or adjoint(lam (n,), Lam (n, n), x (n,), u, dt, params) ->
    (A' lam, A' Lam A) with A = df/dx at x: the backward step of
    :func:`ukf_filter_smoother`, for a transition whose structure makes it
    cheaper than forming A (None: A by forward-mode differentiation, two n x n
    matmuls).
    """

    f: Callable
    Q: Callable
    moments: Optional[Callable] = None
    adjoint: Optional[Callable] = None


class MeasurementModel(NamedTuple):
    """One sensor: h(x, u, params) -> (m,), R(x, u, params) -> (m, m).

    gate_prob: None (no gate) or a Python float in (0, 1), the chi-square
    probability below which the NIS of the observed elements must lie.
    gate_reopen: None (the gate never reopens) or a Python int K >= 1: after
    K consecutive refusals the gate is open until an update passes it again.
    moments: None, or moments(mean, cov, u, params) -> (y_hat (m,), Pyy (m, m),
    Pxy (n, m)), the Gaussian moments of h(x) without R, where they have a
    closed form (a linear h: H m + c, H P H', P H'); the update then takes no
    square root.
    """

    h: Callable
    R: Callable
    gate_prob: Optional[float] = None
    gate_reopen: Optional[int] = None
    moments: Optional[Callable] = None


class UKFInputs(NamedTuple):
    """One log, T steps.

    dt: (T,) s. u: input pytree with leading axis T (or None). ys: tuple, one
    (T, m_i) array per measurement model (NaN = missing). masks: tuple of
    (T, m_i) bool (True = present) or None entries / None (all present where
    finite).
    """

    dt: Array
    u: Any
    ys: tuple
    masks: Any = None


class UKFOutput(NamedTuple):
    """Filter output for T steps, n states, S sensors.

    filtered_means (T, n), filtered_covs (T, n, n): after step k's updates.
    predicted_means (T, n), predicted_covs (T, n, n): after step k's predict
    (None with ``store_predicted=False``; the smoother needs them).
    predicted_cross_covs (T, n, n): C_k = sum wc (X_i - m_(k-1)) (f(X_i) -
    m^-_k)', the cross covariance of step k's predict between the state before
    it (the sigma points X_i of step k-1's posterior) and after it, and
    predict_root_health (T,) int32: the HEALTH_* bits of that predict's
    square root; both with ``store_predicted=True`` (None otherwise), so the
    smoother need not push the sigma points through f again.
    log_likelihood (): sum of log_likelihoods (T,), each the Gaussian log
    density of the used observed innovations of that step.
    health (T,) int32: HEALTH_* bit flags. sensor_status (T, S) int8:
    SENSOR_* codes. nis (T, S): normalised innovation squared of the observed
    elements (0 where SENSOR_MISSING or SENSOR_FAILED). n_observed (T, S) int32.
    """

    filtered_means: Array
    filtered_covs: Array
    predicted_means: Optional[Array]
    predicted_covs: Optional[Array]
    log_likelihood: Array
    log_likelihoods: Array
    health: Array
    sensor_status: Array
    nis: Array
    n_observed: Array
    predicted_cross_covs: Optional[Array] = None
    predict_root_health: Optional[Array] = None


class UpdateResult(NamedTuple):
    """One sensor update: posterior mean (n,), cov (n, n), log_likelihood (),
    nis (), n_observed () int32, status () int8 SENSOR_*, health () int32.

    linearisation (with ``ukf_update(..., linearise=True)``, else None): (W (m, n),
    Hb (m, n), e (m,)) of the update as applied, in whitened form: S = Ls Ls',
    W = Ls^-1 Pxy', e = Ls^-1 v and Hb = Ls^-1 H, H = Pxy' P^-1 the statistical
    linearisation of h (its Jacobian for a linear h); zeros where no update
    was applied. What :func:`ukf_filter_smoother`'s backward pass needs.
    """

    mean: Array
    cov: Array
    log_likelihood: Array
    nis: Array
    n_observed: Array
    status: Array
    health: Array
    linearisation: Any = None


class SmootherOutput(NamedTuple):
    """Smoothed means (T, n), covs (T, n, n), health (T,) int32 (HEALTH_* of the
    sigma-point square root; HEALTH_UPDATE_FAILED where a smoothing step was
    non-finite and the filtered estimate was kept)."""

    means: Array
    covs: Array
    health: Array


# ---------------------------------------------------------------------------
# Sigma points and the unscented transform


def merwe_weights(n: int, sigma_params: SigmaPointParams = SigmaPointParams()):
    """Merwe weights for an n-state: (wm (2n+1,), wc (2n+1,), c = sqrt(n + lambda)).

    n is static; alpha, beta, kappa may be traced.
    """
    alpha, beta, kappa = (jnp.asarray(v, jnp.float64) for v in sigma_params)
    lam = alpha**2 * (n + kappa) - n
    w = 0.5 / (n + lam)
    wm = jnp.full(2 * n + 1, w).at[0].set(lam / (n + lam))
    wc = wm.at[0].add(1.0 - alpha**2 + beta)
    return wm, wc, jnp.sqrt(n + lam)


def _sym(P: Array) -> Array:
    return 0.5 * (P + P.T)


def _all_finite(*xs) -> Array:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in xs]))


#: Columns of a Cholesky step (:func:`cholesky_lower`): the update of a block's
#: columns by the columns left of it is one fused multiply-reduce, the columns
#: inside the block follow elementwise. 6 was fastest of 1-18 at n = 18 on XLA
#: CPU (docs/decisions.md, "UKF step (issue 11/12)").
CHOLESKY_BLOCK = 6


def cholesky_lower(A: Array, block: int = CHOLESKY_BLOCK) -> Array:
    """Lower Cholesky factor of a symmetric A (n, n) in plain jnp ops.

    Left-looking by blocks of ``block`` columns (default CHOLESKY_BLOCK, the
    size the filter uses; other sizes for benchmarks/bench_step_pieces.py), n
    static steps in all,
    no LAPACK call, so it is safe at any vmap batch size and from any number of
    threads (module doc). The products with the columns already done are an
    elementwise multiply and a sum (XLA fuses them into one loop), not a dot.
    NaN where A is not positive definite (a pivot <= 0 or not finite).
    """
    n = A.shape[-1]
    rows = jnp.arange(n)
    L = jnp.zeros_like(A)
    for j0 in range(0, n, block):
        j1 = min(j0 + block, n)
        V = A[:, j0:j1]
        if j0:
            V = V - jnp.sum(L[:, None, :j0] * L[None, j0:j1, :j0], axis=2)
        cols = []
        for i in range(j1 - j0):
            j = j0 + i
            v = V[:, i]
            for c in cols:
                v = v - c * c[j]
            ljj = jnp.sqrt(jnp.where(v[j] > 0, v[j], jnp.nan))
            cols.append(jnp.where(rows > j, v / ljj, jnp.where(rows == j, ljj, 0.0)))
        L = L.at[:, j0:j1].set(jnp.stack(cols, axis=1))
    return L


def _diagonal_block_inverses(L: Array):
    """Inverses of L's diagonal blocks of CHOLESKY_BLOCK (the last padded with the
    identity), all blocks at once: CHOLESKY_BLOCK forward-substitution steps on
    (blocks, b) rows. Returns (Dinv (blocks, b, b), Lp (m, m) L padded with the
    identity to m = blocks * b)."""
    n, b = L.shape[-1], CHOLESKY_BLOCK
    nb = -(-n // b)
    m = nb * b
    Lp = L if m == n else jnp.eye(m, dtype=L.dtype).at[:n, :n].set(L)
    D = jnp.stack([Lp[k * b:(k + 1) * b, k * b:(k + 1) * b] for k in range(nb)])
    eye = jnp.eye(b, dtype=L.dtype)
    X = []
    for i in range(b):
        r = jnp.broadcast_to(eye[i], (nb, b))
        if X:
            r = r - jnp.sum(D[:, i, :i, None] * jnp.stack(X, axis=1), axis=1)
        X.append(r / D[:, i, i][:, None])
    return jnp.stack(X, axis=1), Lp


def _pad_rows(B: Array, m: int) -> Array:
    n = B.shape[0]
    return B if m == n else jnp.concatenate([B, jnp.zeros((m - n,) + B.shape[1:], B.dtype)])


def _blocked(L: Array) -> bool:
    return L.shape[-1] > CHOLESKY_BLOCK


def solve_lower(L: Array, B: Array) -> Array:
    """X with L X = B: L (n, n) lower triangular, B (n,) or (n, k); plain jnp
    forward substitution (no LAPACK call). For n > CHOLESKY_BLOCK by blocks: the
    diagonal blocks' inverses (all at once, :func:`_diagonal_block_inverses`),
    then one matmul pair a block row."""
    n = L.shape[-1]
    B2 = B[:, None] if B.ndim == 1 else B
    if _blocked(L):
        b = CHOLESKY_BLOCK
        Dinv, Lp = _diagonal_block_inverses(L)
        Bp = _pad_rows(B2, Lp.shape[-1])
        xs = []
        for k in range(Dinv.shape[0]):
            r = Bp[k * b:(k + 1) * b]
            if xs:
                r = r - Lp[k * b:(k + 1) * b, :k * b] @ jnp.concatenate(xs)
            xs.append(Dinv[k] @ r)
        X = jnp.concatenate(xs)[:n]
        return X[:, 0] if B.ndim == 1 else X
    xs = []
    for j in range(n):
        r = B2[j]
        if xs:
            r = r - L[j, :j] @ jnp.stack(xs)
        xs.append(r / L[j, j])
    X = jnp.stack(xs)
    return X[:, 0] if B.ndim == 1 else X


def solve_lower_t(L: Array, B: Array) -> Array:
    """X with L' X = B: L (n, n) lower triangular, B (n,) or (n, k); plain jnp
    back substitution (no LAPACK call; by blocks for n > CHOLESKY_BLOCK, as
    :func:`solve_lower`)."""
    n = L.shape[-1]
    B2 = B[:, None] if B.ndim == 1 else B
    if _blocked(L):
        b = CHOLESKY_BLOCK
        Dinv, Lp = _diagonal_block_inverses(L)
        Bp = _pad_rows(B2, Lp.shape[-1])
        nb = Dinv.shape[0]
        xs = [None] * nb
        for k in range(nb - 1, -1, -1):
            r = Bp[k * b:(k + 1) * b]
            if k < nb - 1:
                r = r - Lp[(k + 1) * b:, k * b:(k + 1) * b].T @ jnp.concatenate(xs[k + 1:])
            xs[k] = Dinv[k].T @ r
        X = jnp.concatenate(xs)[:n]
        return X[:, 0] if B.ndim == 1 else X
    xs = [None] * n
    for j in range(n - 1, -1, -1):
        r = B2[j]
        if j < n - 1:
            r = r - L[j + 1:, j] @ jnp.stack(xs[j + 1:])
        xs[j] = r / L[j, j]
    X = jnp.stack(xs)
    return X[:, 0] if B.ndim == 1 else X


def inv_lower(L: Array) -> Array:
    """L^-1 (n, n) of a lower triangular L, plain jnp (:func:`solve_lower` of the
    identity). Used where many right-hand sides share one factor: the RTS gain
    C P^-1 = (C L^-T) L^-1 is then two matmuls."""
    return solve_lower(L, jnp.eye(L.shape[-1], dtype=L.dtype))


def cho_solve_lower(L: Array, B: Array) -> Array:
    """X with (L L') X = B, L the lower Cholesky factor (n, n); B (n,) or (n, k)."""
    return solve_lower_t(L, solve_lower(L, B))


_chol = cholesky_lower


def _modified_cholesky(C: Array):
    """Gill-Murray-Wright modified Cholesky of a symmetric C (n, n) with a diagonal
    of order 1: pivot j is raised to max(|d_j|, PIVOT_FLOOR_REL, theta_j^2 /
    beta^2) (theta_j = max |column below the pivot|, beta^2 = max(max|C_jj|,
    max|C_ij| / sqrt(n^2 - 1), eps)), so that L L' = C + diag(e), e >= 0.

    Returns (L (n, n), e (n,)); e = 0 where the pivot was kept. Finite for a
    finite C.
    """
    n = C.shape[-1]
    rows = jnp.arange(n)
    gamma = jnp.max(jnp.abs(jnp.diag(C)))
    xi = jnp.max(jnp.where(jnp.eye(n, dtype=bool), 0.0, jnp.abs(C)))
    beta2 = jnp.maximum(jnp.maximum(gamma, xi / math.sqrt(max(n * n - 1, 1))),
                        jnp.finfo(C.dtype).eps)
    def column(j, carry):
        # a fori_loop (this is the rare path: small program, little compile time)
        L, e = carry
        v = C[:, j] - L @ L[j]            # L's columns >= j are still zero
        theta = jnp.max(jnp.where(rows > j, jnp.abs(v), 0.0))
        dj = jnp.maximum(jnp.maximum(jnp.abs(v[j]), PIVOT_FLOOR_REL), theta ** 2 / beta2)
        ljj = jnp.sqrt(dj)
        col = jnp.where(rows > j, v / ljj, jnp.where(rows == j, ljj, 0.0))
        return L.at[:, j].set(col), e.at[j].set(dj - v[j])

    return lax.fori_loop(0, n, column, (jnp.zeros_like(C), jnp.zeros(n, C.dtype)))


def safe_sqrt(cov: Array):
    """Square root of a covariance by the repair chain of the module doc.

    cov: (n, n). Returns (root (n, n) with root root' = cov_used, cov_used
    (n, n) symmetric, health int32 HEALTH_JITTER / HEALTH_MODIFIED_CHOLESKY /
    0). cov_used - cov is a non-negative diagonal (a repair only adds
    variance). Plain jnp ops only (no LAPACK call). A non-finite cov gives a
    non-finite root (caught by the callers' guards).
    """
    cov = _sym(cov)
    L = cholesky_lower(cov)

    def repair(_):
        # scale-free: work on C = D^-1/2 (cov + jitter) D^-1/2, D = floored |diag cov|
        d = jnp.abs(jnp.diag(cov))
        d = jnp.maximum(d, jnp.maximum(1e-6 * jnp.max(d), _TINY))
        cj = cov + jnp.diag(JITTER_REL * d)
        s = jnp.sqrt(d)
        Lc, e = _modified_cholesky(cj / jnp.outer(s, s))
        raised = jnp.any(e > 0)
        return (s[:, None] * Lc, cj + jnp.diag(d * e),
                jnp.where(raised, HEALTH_MODIFIED_CHOLESKY, HEALTH_JITTER).astype(jnp.int32))

    return lax.cond(_all_finite(L), lambda _: (L, cov, jnp.int32(0)), repair, None)


def sigma_points(mean: Array, cov: Array,
                 sigma_params: SigmaPointParams = SigmaPointParams()):
    """Merwe sigma points of N(mean, cov).

    Returns (points (2n+1, n), wm (2n+1,), wc (2n+1,), cov_used (n, n), health).
    Ordering: mean, mean + c root[:, j] (j = 0..n-1), mean - c root[:, j].
    """
    n = mean.shape[-1]
    wm, wc, c = merwe_weights(n, sigma_params)
    root, cov_used, health = safe_sqrt(cov)
    S = c * root.T
    pts = jnp.concatenate([mean[None, :], mean[None, :] + S, mean[None, :] - S], axis=0)
    return pts, wm, wc, cov_used, health


def _moments(pts: Array, wm: Array, wc: Array):
    m = wm @ pts
    d = pts - m
    return m, (d.T * wc) @ d, d


@partial(jax.jit, static_argnames=("fn",))
def unscented_transform(mean: Array, cov: Array, fn: Callable,
                        sigma_params: SigmaPointParams = SigmaPointParams()):
    """Push N(mean, cov) through fn: (n,) -> (p,) by the unscented transform.

    Returns (mean (p,), cov (p, p)), no noise added. For T steps, vmap it over
    (mean (T, n), cov (T, n, n)). Jitted with fn static (pass the same function
    object to reuse the compiled code).
    """
    pts, wm, wc, _, _ = sigma_points(mean, cov, sigma_params)
    y = jax.vmap(fn)(pts)
    m, P, _ = _moments(y, wm, wc)
    return m, _sym(P)


# ---------------------------------------------------------------------------
# Predict and update


def _inputs_finite(u, dt) -> Array:
    leaves = [jnp.asarray(x) for x in jax.tree_util.tree_leaves(u)]
    leaves = [x for x in leaves if jnp.issubdtype(x.dtype, jnp.inexact)]
    return _all_finite(jnp.asarray(dt), *leaves)


def _predict(mean, cov, u, dt, process, params, sigma_params):
    # ukf_predict, plus the cross covariance C and the square root's health bits
    if process.moments is not None:
        m, P, C = process.moments(mean, cov, u, dt, params)
        root_health = jnp.zeros((), jnp.int32)
    else:
        pts, wm, wc, cov_used, root_health = sigma_points(mean, cov, sigma_params)
        fx = jax.vmap(process.f, in_axes=(0, None, None, None))(pts, u, dt, params)
        m, P, d = _moments(fx, wm, wc)
        C = ((pts - mean).T * wc) @ d
    P = _sym(P + process.Q(mean, u, dt, params))
    ok = _all_finite(m, P)
    health = root_health | jnp.where(_inputs_finite(u, dt), 0, HEALTH_BAD_INPUT).astype(jnp.int32)
    health = health | jnp.where(ok, 0, HEALTH_PREDICT_FAILED).astype(jnp.int32)
    # a failed predict keeps the posterior: x' = x, so its cross covariance is P
    return (jnp.where(ok, m, mean), jnp.where(ok, P, _sym(cov)), health,
            jnp.where(ok, C, _sym(cov)), root_health)


def ukf_predict(mean: Array, cov: Array, u: Any, dt: Array, process: ProcessModel,
                params: Any = None, sigma_params: SigmaPointParams = SigmaPointParams()):
    """Predict N(mean, cov) over dt seconds with input u.

    Returns (mean (n,), cov (n, n), health int32). On a non-finite result the
    input mean and covariance are returned with HEALTH_PREDICT_FAILED.
    """
    return _predict(mean, cov, u, dt, process, params, sigma_params)[:3]


def _chi2_table(gate_prob: Optional[float], m: int) -> Optional[np.ndarray]:
    if gate_prob is None:
        return None
    table = np.zeros(m + 1)
    table[1:] = chi2.ppf(float(gate_prob), np.arange(1, m + 1))
    return table


def ukf_update(mean: Array, cov: Array, y: Array, mask: Optional[Array], u: Any,
               measurement: MeasurementModel, params: Any = None,
               sigma_params: SigmaPointParams = SigmaPointParams(),
               gate_open: Any = False, linearise: bool = False) -> UpdateResult:
    """Update N(mean, cov) with one sensor's measurement y (m,).

    mask: (m,) bool, True = present (None: all present); non-finite y elements
    are missing too. Sigma points are generated afresh from (mean, cov).
    gate_open: () bool, apply the update even outside the gate
    (``SENSOR_REOPENED``; the filter sets it from ``gate_reopen``).
    """
    y = jnp.asarray(y)
    m_dim = y.shape[-1]
    present = jnp.ones(m_dim, bool) if mask is None else jnp.asarray(mask, bool)
    finite_y = jnp.isfinite(y)
    obs = present & finite_y
    n_obs = jnp.sum(obs).astype(jnp.int32)
    nan_flag = jnp.where(jnp.any(present & ~finite_y), HEALTH_NAN_MEASUREMENT, 0).astype(jnp.int32)
    table = _chi2_table(measurement.gate_prob, m_dim)
    cov = _sym(cov)

    n = mean.shape[-1]

    def observe(_):
        if measurement.moments is not None:
            y_hat, Pyy, Pxy = measurement.moments(mean, cov, u, params)
            cov_used, health = cov, jnp.zeros((), jnp.int32)
            if y_hat.shape != (m_dim,):
                raise ValueError(f"measurement moments return y_hat of shape {y_hat.shape}, "
                                 f"but its data have {m_dim} elements per step")
            if linearise:   # a linear h: its Jacobian is the linearisation
                H = jax.jacfwd(measurement.h)(mean, u, params)
        else:
            pts, wm, wc, cov_used, health = sigma_points(mean, cov, sigma_params)
            hy = jax.vmap(measurement.h, in_axes=(0, None, None))(pts, u, params)
            if hy.shape != (pts.shape[0], m_dim):
                raise ValueError(f"measurement h returns shape {hy.shape[1:]}, "
                                 f"but its data have {m_dim} elements per step")
            y_hat, Pyy, dy = _moments(hy, wm, wc)
            Pxy = ((pts - mean).T * wc) @ dy
            if linearise:   # H = Pxy' P^-1 through the sigma points' own root
                root = (pts[1:n + 1] - mean).T / merwe_weights(n, sigma_params)[2]
                H = solve_lower_t(root, solve_lower(root, Pxy)).T
        S = Pyy + measurement.R(mean, u, params)
        # masked rows/columns: identity in S, zero in Pxy, zero innovation
        both = obs[:, None] & obs[None, :]
        S = jnp.where(both, _sym(S), jnp.eye(m_dim, dtype=S.dtype))
        Pxy = jnp.where(obs[None, :], Pxy, 0.0)
        v = jnp.where(obs, jnp.where(obs, y, 0.0) - y_hat, 0.0)
        Ls = _chol(S)
        # one triangular solve for Ls^-1 [Pxy' | v]
        We = solve_lower(Ls, jnp.concatenate([Pxy.T, v[:, None]], axis=1))
        W, e = We[:, :-1], We[:, -1]
        nis = e @ e
        loglik = -0.5 * (nis + 2.0 * jnp.sum(jnp.log(jnp.diag(Ls))) + n_obs * _LOG_2PI)
        new_mean = mean + W.T @ e
        new_cov = _sym(cov_used - W.T @ W)
        passed = jnp.bool_(True) if table is None else nis <= jnp.asarray(table)[n_obs]
        ok = _all_finite(new_mean, new_cov, loglik)
        reopened = ~passed & jnp.asarray(gate_open, bool)
        apply = (passed | reopened) & ok
        status = jnp.where(~ok, SENSOR_FAILED,
                           jnp.where(passed, SENSOR_USED,
                                     jnp.where(reopened, SENSOR_REOPENED, SENSOR_GATED))
                           ).astype(jnp.int8)
        health = health | jnp.where(status == SENSOR_GATED, HEALTH_GATE_REJECTED, 0).astype(jnp.int32)
        health = health | jnp.where(status == SENSOR_REOPENED, HEALTH_GATE_REOPENED,
                                    0).astype(jnp.int32)
        health = health | jnp.where(status == SENSOR_FAILED, HEALTH_UPDATE_FAILED, 0).astype(jnp.int32)
        lin = ()
        if linearise:
            Hb = solve_lower(Ls, jnp.where(obs[:, None], H, 0.0))
            lin = (jnp.where(apply, W, 0.0), jnp.where(apply, Hb, 0.0), jnp.where(apply, e, 0.0))
        return (jnp.where(apply, new_mean, mean), jnp.where(apply, new_cov, cov),
                jnp.where(apply, loglik, 0.0), jnp.where(ok, nis, 0.0), status, health) + lin

    def skip(_):
        zero = jnp.zeros((), mean.dtype)
        lin = ()
        if linearise:
            lin = (jnp.zeros((m_dim, n), mean.dtype), jnp.zeros((m_dim, n), mean.dtype),
                   jnp.zeros(m_dim, mean.dtype))
        return (mean, cov, zero, zero, jnp.int8(SENSOR_MISSING), jnp.int32(0)) + lin

    # nothing observed: skip the sigma points and solves (lax.cond, so on one log
    # the work is not done; under vmap both branches run and are selected)
    res = lax.cond(n_obs > 0, observe, skip, None)
    new_mean, new_cov, loglik, nis, status, health = res[:6]
    return UpdateResult(mean=new_mean, cov=new_cov, log_likelihood=loglik, nis=nis,
                        n_observed=n_obs, status=status, health=health | nan_flag,
                        linearisation=res[6:] if linearise else None)


# ---------------------------------------------------------------------------
# Filter and smoother over a log


def _check_models(process, measurements, inputs):
    if not isinstance(process, ProcessModel):
        raise TypeError("process must be a ProcessModel(f, Q)")
    if not (callable(process.f) and callable(process.Q)):
        raise TypeError("ProcessModel f and Q must be callables (x, u, dt, params); "
                        "wrap a constant Q as lambda x, u, dt, p: Q")
    if process.moments is not None and not callable(process.moments):
        raise TypeError("ProcessModel moments must be None or a callable "
                        "(mean, cov, u, dt, params) -> (mean, cov, cross)")
    measurements = tuple(measurements)
    for i, mm in enumerate(measurements):
        if not isinstance(mm, MeasurementModel):
            raise TypeError(f"measurements[{i}] must be a MeasurementModel(h, R, gate_prob)")
        if not (callable(mm.h) and callable(mm.R)):
            raise TypeError(f"measurements[{i}]: h and R must be callables (x, u, params); "
                            "wrap a constant R as lambda x, u, p: R")
        if mm.gate_prob is not None and not (isinstance(mm.gate_prob, float)
                                             and 0.0 < mm.gate_prob < 1.0):
            raise ValueError(f"measurements[{i}].gate_prob must be None or a Python "
                             f"float in (0, 1), got {mm.gate_prob!r}")
        if mm.moments is not None and not callable(mm.moments):
            raise TypeError(f"measurements[{i}].moments must be None or a callable "
                            "(mean, cov, u, params) -> (y_hat, Pyy, Pxy)")
        if mm.gate_reopen is not None and not (type(mm.gate_reopen) is int
                                               and mm.gate_reopen >= 1):
            raise ValueError(f"measurements[{i}].gate_reopen must be None or a Python "
                             f"int >= 1, got {mm.gate_reopen!r}")
    ys = tuple(inputs.ys)
    if len(ys) != len(measurements):
        raise ValueError(f"inputs.ys has {len(ys)} arrays but there are "
                         f"{len(measurements)} measurement models")
    masks = inputs.masks
    masks = (None,) * len(ys) if masks is None else tuple(masks)
    if len(masks) != len(ys):
        raise ValueError(f"inputs.masks has {len(masks)} entries, inputs.ys {len(ys)}")
    T = jnp.shape(inputs.dt)[0]
    for i, (yi, mi) in enumerate(zip(ys, masks)):
        if jnp.ndim(yi) != 2 or jnp.shape(yi)[0] != T:
            raise ValueError(f"inputs.ys[{i}] must have shape (T={T}, m), got {jnp.shape(yi)}")
        if mi is not None and jnp.shape(mi) != jnp.shape(yi):
            raise ValueError(f"inputs.masks[{i}] shape {jnp.shape(mi)} != ys shape "
                             f"{jnp.shape(yi)}")
    return measurements, UKFInputs(inputs.dt, inputs.u, ys, masks)


def ukf_filter(process: ProcessModel, measurements: Sequence[MeasurementModel],
               init_mean: Array, init_cov: Array, inputs: UKFInputs, params: Any = None,
               sigma_params: SigmaPointParams = SigmaPointParams(),
               store_predicted: bool = True, unroll: int = 1) -> UKFOutput:
    """Run the UKF over one log (a ``lax.scan``; vmap it over logs).

    process, measurements: the models (static: hashed by identity).
    init_mean (n,), init_cov (n, n): belief before step 0. inputs: UKFInputs.
    params: pytree passed to every model callable. store_predicted: keep the
    predicted moments (needed by :func:`ukf_smoother`). unroll: scan unroll.
    """
    measurements, inputs = _check_models(process, measurements, inputs)
    return _ukf_filter(process, measurements, jnp.asarray(init_mean, jnp.float64),
                       jnp.asarray(init_cov, jnp.float64), inputs, params,
                       SigmaPointParams(*sigma_params), store_predicted, unroll)


def ukf_step(carry: tuple, xs: tuple, process: ProcessModel,
             measurements: Sequence[MeasurementModel], params: Any = None,
             sigma_params: SigmaPointParams = SigmaPointParams(),
             store_predicted: bool = False, linearise: bool = False) -> tuple:
    """One step of :func:`ukf_filter` (its scan body), for streaming use.

    carry: (mean (n,), cov (n, n), refused (S,) int32: consecutive gate
    refusals per sensor; start from zeros). xs: (dt (), u, ys tuple of (m_i,),
    masks tuple of (m_i,) bool). measurements: a tuple of MeasurementModel.
    Returns (carry, (mean, cov, pred, log_likelihood, health, status (S,),
    nis (S,), n_observed (S,))), pred = (pm, pc, cross_cov, root_health) of
    the predict (:class:`UKFOutput`) with store_predicted, else None. With
    linearise, a ninth element: each sensor's :attr:`UpdateResult.linearisation`.
    Scanning it over a log gives exactly :func:`ukf_filter`.
    """
    mean, cov, refused = carry
    dt, u, ys, masks = xs
    mean, cov, health, cross, root_health = _predict(mean, cov, u, dt, process, params,
                                                     sigma_params)
    pm, pc = mean, cov
    ll = jnp.zeros((), mean.dtype)
    stats = []
    new_refused = []
    lins = []
    for i, (mm, y, mk) in enumerate(zip(measurements, ys, masks)):
        gate_open = (False if mm.gate_reopen is None
                     else refused[i] >= mm.gate_reopen)
        r = ukf_update(mean, cov, y, mk, u, mm, params, sigma_params, gate_open, linearise)
        lins.append(r.linearisation)
        mean, cov = r.mean, r.cov
        ll = ll + r.log_likelihood
        health = health | r.health
        stats.append((r.status, r.nis, r.n_observed))
        # consecutive refusals: +1 when refused or applied while reopened,
        # reset when an update passes, kept when nothing was observed
        new_refused.append(jnp.where(r.status == SENSOR_USED, 0,
                                     jnp.where((r.status == SENSOR_GATED)
                                               | (r.status == SENSOR_REOPENED),
                                               refused[i] + 1, refused[i])))
    refused = jnp.stack(new_refused).astype(jnp.int32) if new_refused else refused
    status = jnp.stack([s[0] for s in stats]) if stats else jnp.zeros(0, jnp.int8)
    nis = jnp.stack([s[1] for s in stats]) if stats else jnp.zeros(0)
    nobs = jnp.stack([s[2] for s in stats]) if stats else jnp.zeros(0, jnp.int32)
    pred = (pm, pc, cross, root_health) if store_predicted else None
    out = (mean, cov, pred, ll, health, status, nis, nobs)
    if linearise:
        out = out + (tuple(lins),)
    return (mean, cov, refused), out


@partial(jax.jit, static_argnums=(0, 1, 7, 8))
def _ukf_filter(process, measurements, init_mean, init_cov, inputs, params,
                sigma_params, store_predicted, unroll):
    def step(carry, xs):
        return ukf_step(carry, xs, process, measurements, params, sigma_params,
                        store_predicted)

    xs = (jnp.asarray(inputs.dt, jnp.float64), inputs.u, inputs.ys, inputs.masks)
    refused0 = jnp.zeros(len(measurements), jnp.int32)
    _, (fm, fc, pred, lls, health, status, nis, nobs) = lax.scan(
        step, (init_mean, _sym(init_cov), refused0), xs, unroll=unroll)
    pm, pc, cross, root_health = pred if store_predicted else (None,) * 4
    return UKFOutput(fm, fc, pm, pc, jnp.sum(lls), lls, health, status, nis, nobs,
                     cross, root_health)


def ukf_smoother(process: ProcessModel, filtered: UKFOutput, inputs: UKFInputs,
                 params: Any = None, sigma_params: SigmaPointParams = SigmaPointParams(),
                 unroll: int = 1, reuse_predict: bool = True) -> SmootherOutput:
    """Unscented RTS smoother over a :func:`ukf_filter` output (backward scan).

    For k = T-2..0: sigma points of the filtered N(m_k, P_k) go through
    f(., u[k+1], dt[k+1]); C = sum wc (X_i - m_k)(f(X_i) - fbar)', the gain
    G = C P^-_{k+1}^-1 (with the Cholesky factor L of the stored predicted
    covariance: G = (C L^-T) L^-1, :func:`inv_lower`),
    m^s_k = m_k + G (m^s_{k+1} - m^-_{k+1}),
    P^s_k = P_k + G (P^s_{k+1} - P^-_{k+1}) G'. Step T-1 is the filtered one.
    inputs, params and sigma_params must be those given to the filter.

    reuse_predict (default): C and the square root's health are those the
    filter's predict of step k+1 computed from the same sigma points and kept
    (``predicted_cross_covs``, ``predict_root_health``), so the smoother's
    step is one Cholesky, one triangular inverse and a few matmuls. False, or
    a filter output without them, pushes the sigma points through f again
    (the same numbers up to rounding: tests/test_ukf.py). With
    ``process.moments`` the filter need not store its predicted moments
    (``store_predicted=False``): the smoother repeats the filter's predict of
    step k+1 from (m_k, P_k), two small matmuls, cheaper than keeping three
    (T, n, n) arrays. For rows at a stride only, :func:`ukf_filter_smoother`.
    """
    have_pred = filtered.predicted_means is not None and filtered.predicted_covs is not None
    if not have_pred and process.moments is None:
        raise ValueError("ukf_smoother needs the predicted moments: run ukf_filter "
                         "with store_predicted=True (or give the process its moments)")
    cross = filtered.predicted_cross_covs
    root_health = filtered.predict_root_health
    if not reuse_predict or cross is None or root_health is None:
        cross = root_health = None
    pm, pc = (filtered.predicted_means, filtered.predicted_covs) if have_pred else (None, None)
    if cross is None and process.moments is not None:
        pm = pc = None                    # repeat the filter's predict instead
    return _ukf_smoother(process, filtered.filtered_means, filtered.filtered_covs, pm, pc,
                         jnp.asarray(inputs.dt, jnp.float64), inputs.u, params,
                         SigmaPointParams(*sigma_params), unroll, cross, root_health)


@partial(jax.jit, static_argnums=(0, 9))
def _ukf_smoother(process, fm, fc, pm, pc, dt, u, params, sigma_params, unroll,
                  cross=None, root_health=None):
    reuse = cross is not None
    repeat = pm is None

    def smooth_one(carry, m, P, dt1, u1, mp, Pp, C, health):
        # smoothed at k (filtered m, P) from smoothed at k + 1 (the carry)
        ms_next, Ps_next = carry
        if repeat:
            mp, Pp, _, C, health = _predict(m, P, u1, dt1, process, params, sigma_params)
        elif not reuse:
            pts, wm, wc, _, health = sigma_points(m, P, sigma_params)
            fx = jax.vmap(process.f, in_axes=(0, None, None, None))(pts, u1, dt1, params)
            C = ((pts - m).T * wc) @ (fx - wm @ fx)
        Li = inv_lower(_chol(_sym(Pp)))
        G = (C @ Li.T) @ Li
        ms = m + G @ (ms_next - mp)
        Ps = _sym(P + G @ (Ps_next - Pp) @ G.T)
        ok = _all_finite(ms, Ps)
        health = health | jnp.where(ok, 0, HEALTH_UPDATE_FAILED).astype(jnp.int32)
        return jnp.where(ok, ms, m), jnp.where(ok, Ps, P), health

    u_next = jax.tree_util.tree_map(lambda a: a[1:], u)
    pm1, pc1 = (None, None) if repeat else (pm[1:], pc[1:])
    cross1, rh1 = (cross[1:], root_health[1:]) if reuse else (None, None)
    zero_health = jnp.zeros((), jnp.int32)

    def each(carry, xs):
        m, P, dt1, u1, mp, Pp, C, health = xs
        ms, Ps, health = smooth_one(carry, m, P, dt1, u1, mp, Pp, C,
                                    zero_health if health is None else health)
        return (ms, Ps), (ms, Ps, health)

    xs = (fm[:-1], fc[:-1], dt[1:], u_next, pm1, pc1, cross1, rh1)
    _, (ms, Ps, health) = lax.scan(each, (fm[-1], fc[-1]), xs, reverse=True, unroll=unroll)
    return SmootherOutput(jnp.concatenate([ms, fm[-1:]], axis=0),
                          jnp.concatenate([Ps, fc[-1:]], axis=0),
                          jnp.concatenate([health, jnp.zeros(1, jnp.int32)]))


def ukf_filter_smoother(process: ProcessModel, measurements: Sequence[MeasurementModel],
                        init_mean: Array, init_cov: Array, inputs: UKFInputs,
                        params: Any = None,
                        sigma_params: SigmaPointParams = SigmaPointParams(),
                        output_stride: int = 1) -> tuple[UKFOutput, SmootherOutput]:
    """The filter and the smoother of one log, with rows at samples 0, s, 2s, ... only.

    The same numbers as :func:`ukf_filter` then :func:`ukf_smoother` (up to
    rounding; tests/test_ukf.py), by the modified Bryson-Frazier recursion: the
    forward pass keeps, per step, the filtered mean and each update's whitened
    linearisation (:attr:`UpdateResult.linearisation`, a few (m, n) rows) instead
    of (T, n, n) covariances; the backward pass carries the adjoint (lambda
    (n,), Lambda (n, n)) through the updates (rank-m corrections where a sensor
    was applied) and through each predict's transition A = df/dx at the
    filtered mean (``process.adjoint``, else two n x n matmuls), with no
    inverse; the smoothed row at k is
    m_k - P_k lambda_k, P_k - P_k Lambda_k P_k. Needs ``process.moments``
    whose cross covariance is P A' (f linear or quadratic in x, as the moments
    are exact only then) and, for measurements with ``moments``, a linear h.

    Returns (UKFOutput with filtered_means (K, n), filtered_covs (K, n, n) at
    the K = ceil(T / s) kept rows, no predicted moments, the per-step fields as
    in :func:`ukf_filter`; SmootherOutput at the same rows, health (T,)).
    """
    if process.moments is None:
        raise ValueError("ukf_filter_smoother needs process.moments (a process whose "
                         "Gaussian moments have a closed form); use ukf_filter and "
                         "ukf_smoother")
    s = int(output_stride)
    if s < 1:
        raise ValueError(f"output_stride must be an int >= 1, got {output_stride!r}")
    measurements, inputs = _check_models(process, measurements, inputs)
    return _ukf_filter_smoother(process, measurements, jnp.asarray(init_mean, jnp.float64),
                                jnp.asarray(init_cov, jnp.float64), inputs, params,
                                SigmaPointParams(*sigma_params), s)


@partial(jax.jit, static_argnums=(0, 1, 7))
def _ukf_filter_smoother(process, measurements, init_mean, init_cov, inputs, params,
                         sigma_params, stride):
    dt = jnp.asarray(inputs.dt, jnp.float64)
    T = dt.shape[0]
    n = init_mean.shape[-1]
    n_out = -(-T // stride)
    n_pad = n_out * stride
    xs_all = (dt, inputs.u, inputs.ys, inputs.masks)

    def at(k):
        return jax.tree_util.tree_map(lambda a: lax.dynamic_index_in_dim(a, k, 0, False),
                                      xs_all)

    # forward: blocks of `stride` steps; a block keeps the posterior of its first step
    def fstep(carry, k):
        state, kept = carry
        valid = k < T
        new_state, out = ukf_step(state, at(jnp.minimum(k, T - 1)), process, measurements,
                                  params, sigma_params, False, True)
        state = jax.tree_util.tree_map(lambda a, b: jnp.where(valid, a, b), new_state, state)
        first = (k % stride) == 0
        kept = (jnp.where(first, state[0], kept[0]), jnp.where(first, state[1], kept[1]))
        _, _, _, ll, health, status, nis, nobs, lins = out
        return (state, kept), (state[0], ll, health, status, nis, nobs, lins)

    def fblock(carry, j):
        carry, per = lax.scan(fstep, carry, j * stride + jnp.arange(stride))
        return carry, (carry[1], per)

    state0 = (init_mean, _sym(init_cov), jnp.zeros(len(measurements), jnp.int32))
    _, ((km, kc), per) = lax.scan(fblock, (state0, (init_mean, init_cov)),
                                  jnp.arange(n_out))
    per = jax.tree_util.tree_map(lambda a: a.reshape((n_pad,) + a.shape[2:])[:T], per)
    fm, lls, health, status, nis, nobs, lins = per

    # backward: the adjoint after step k's updates (lambda_k, Lambda_k), from T-1 down
    eye = jnp.eye(n, dtype=init_mean.dtype)

    def undo_updates(lam, Lam, lin_k):
        for W, Hb, e in reversed(lin_k):           # the last sensor applied first
            def correct(args):
                lam, Lam = args
                M = eye - W.T @ Hb                    # I - K H
                return (M.T @ lam - Hb.T @ e, M.T @ Lam @ M + Hb.T @ Hb)
            lam, Lam = lax.cond(jnp.any(W != 0.0), correct, lambda a: a, (lam, Lam))
        return lam, Lam

    def bstep(carry, k):
        # in: the adjoint after step k+1's updates; out: after step k's
        lam, Lam = carry
        valid = k <= T - 2
        kk = jnp.minimum(k, T - 2)
        lin = jax.tree_util.tree_map(lambda a: lax.dynamic_index_in_dim(a, kk + 1, 0, False),
                                     lins)
        lam1, Lam1 = undo_updates(lam, Lam, lin)       # before step k+1's updates
        dt1, u1, _, _ = at(kk + 1)
        m_k = lax.dynamic_index_in_dim(fm, kk, 0, False)
        if process.adjoint is None:
            A = jax.jacfwd(process.f)(m_k, u1, dt1, params)
            lam_a, Lam_a = A.T @ lam1, A.T @ Lam1 @ A
        else:
            lam_a, Lam_a = process.adjoint(lam1, Lam1, m_k, u1, dt1, params)
        # a failed predict kept the posterior: the transition is the identity there
        failed = (lax.dynamic_index_in_dim(health, kk + 1, 0, False)
                  & HEALTH_PREDICT_FAILED) != 0
        lam_k, Lam_k = jnp.where(failed, lam1, lam_a), jnp.where(failed, Lam1, Lam_a)
        return (jnp.where(valid, lam_k, lam), jnp.where(valid, Lam_k, Lam)), None

    def bblock(carry, j):
        carry, _ = lax.scan(bstep, carry, j * stride + jnp.arange(stride - 1, -1, -1))
        return carry, carry

    lam0 = (jnp.zeros(n, init_mean.dtype), jnp.zeros((n, n), init_mean.dtype))
    _, (lam_rows, Lam_rows) = lax.scan(bblock, lam0, jnp.arange(n_out), reverse=True)

    def row(m, P, lam, Lam):
        ms = m - P @ lam
        Ps = _sym(P - P @ Lam @ P)
        ok = _all_finite(ms, Ps)
        return (jnp.where(ok, ms, m), jnp.where(ok, Ps, P),
                jnp.where(ok, 0, HEALTH_UPDATE_FAILED).astype(jnp.int32))

    sm, sc, row_health = jax.vmap(row)(km, kc, lam_rows, Lam_rows)
    sm_health = jnp.zeros(n_pad, jnp.int32).at[jnp.arange(n_out) * stride].set(row_health)[:T]
    filtered = UKFOutput(km, kc, None, None, jnp.sum(lls), lls, health, status, nis, nobs)
    return filtered, SmootherOutput(sm, sc, sm_health)


def describe_health(flags: int) -> list[str]:
    """Names of the HEALTH_* bits set in one flag value (host side)."""
    return [name for bit, name in _HEALTH_NAMES.items() if int(flags) & bit]
