"""Sine and cosine in plain jnp arithmetic, for the chain's hot loops.

XLA CPU (jax 0.10) evaluates float64 ``sin`` and ``cos`` one element at a
time, at 10-20 ns each; the output transform and the camera model spend most
of their time there. :func:`sincos` is fdlibm's algorithm written in jnp: the
argument reduced by multiples of pi/2 (Cody-Waite, pi/2 split in a 33-bit head
and its tail), fdlibm's minimax polynomials (``__kernel_sin``,
``__kernel_cos``) on [-pi/4, pi/4] and the quadrant's signs, all elementwise
arithmetic that XLA fuses and vectorises: about eight times faster
(benchmarks/bench_trig.py; docs/decisions.md, "Fast sine and cosine").

Accuracy: within 2.3e-16 of numpy's on [-10, 10] rad and within 3 ulp up to
|x| = 1e5 (tests/test_trig.py); the chain's angles are below 10 rad. Above
:data:`MAX_ABS_RAD` the reduction would lose digits, so the result is NaN
there, as it is for NaN and +-inf.
Derivatives are exact in terms of the pair (d sin = cos dx, d cos = -sin dx).
The simulator keeps ``jnp.sin``/``jnp.cos`` (endostate.sim is not changed by
this).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

__all__ = ["sincos", "sin", "cos", "MAX_ABS_RAD"]

#: Largest |x| taken (rad); k pi/2's head is exact for |k| < 2^20.
MAX_ABS_RAD = 1e6

_TWO_OVER_PI = 6.36619772367581382433e-01
_PIO2_HI = 1.57079632673412561417e+00    # first 33 bits of pi/2
_PIO2_LO = 6.07710050650619224932e-11    # pi/2 - _PIO2_HI
# fdlibm k_sin.c S1..S6 and k_cos.c C1..C6
_S = (-1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04,
      2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10)
_C = (4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05,
      -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11)


def _horner(z: Array, coeffs: tuple) -> Array:
    p = coeffs[-1]
    for c in coeffs[-2::-1]:
        p = p * z + c
    return p


def _sincos(x: Array) -> tuple[Array, Array]:
    x = jnp.asarray(x, jnp.result_type(x, float))
    k = jnp.round(x * _TWO_OVER_PI)
    r = (x - k * _PIO2_HI) - k * _PIO2_LO            # x - k pi/2, |r| <= pi/4 (+ rounding)
    z = r * r
    s = r + r * z * _horner(z, _S)
    c = 1.0 - 0.5 * z + z * z * _horner(z, _C)
    quadrant = jnp.where(jnp.isfinite(k), k, 0.0).astype(jnp.int64) & 3
    swap = (quadrant & 1) == 1
    sin = jnp.where(swap, c, s)
    cos = jnp.where(swap, s, c)
    sin = jnp.where(quadrant >= 2, -sin, sin)
    sin = jnp.where(x == 0, x, sin)                  # signed zero: sin(-0) = -0
    cos = jnp.where((quadrant == 1) | (quadrant == 2), -cos, cos)
    taken = jnp.abs(x) <= MAX_ABS_RAD
    return jnp.where(taken, sin, jnp.nan), jnp.where(taken, cos, jnp.nan)


@jax.custom_jvp
def sincos(x: Array) -> tuple[Array, Array]:
    """(sin x, cos x), elementwise, any shape; float64 in, float64 out (module doc)."""
    return _sincos(x)


@sincos.defjvp
def _sincos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = sincos(x)
    return (s, c), (c * dx, -s * dx)


def sin(x: Array) -> Array:
    """sin x of :func:`sincos` (XLA drops the unused cosine)."""
    return sincos(x)[0]


def cos(x: Array) -> Array:
    """cos x of :func:`sincos` (XLA drops the unused sine)."""
    return sincos(x)[1]
