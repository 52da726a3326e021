"""Sine, cosine and arctangent written as polynomials of plain arithmetic.

On the CPU, XLA's ``sin``, ``cos`` and ``atan2`` were far slower than its arithmetic: in a
one-core trace of the physics the ``atan2`` kernel alone took 14 ns a drone-substep, nearly as
much as the rate controller and the allocation together (benchmarks/README.md; which code XLA
emits for them was not read, but the cost is that of one scalar library call an element). These
versions are the classical single-precision ones (Cody-Waite argument reduction and the
minimax polynomials of Cephes' ``sinf``, ``cosf`` and ``atanf``), so every operation in them
vectorises on the CPU and runs as ordinary arithmetic on a GPU.

Accuracy, checked in ``tests/test_trig.py`` against float64 NumPy: sine and cosine within
2e-7 absolute for |x| <= 1e4 (the reduction's error grows with |x| beyond that; physics angles
are a few radians), arctangent within 3 float32 ulps of the true angle. NaN in gives NaN out.
``atan2`` reads a negative zero as a positive one (IEEE's atan2 gives pi, not 0, for (0, -0)):
no physics value depends on it, and comparisons are all the GPU kernel's lowering needs.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

# pi/2 split into three float32 parts (Cephes' DP1..DP3 times two). The first has 8 significant
# bits and the second 13, so j times each is exact for |j| < 2**16 and 2**11 (|x| < 3,200): the
# reduced argument keeps its low bits.
_PIO2_A = 1.5703125
_PIO2_B = 4.837512969970703125e-4
_PIO2_C = 7.549789948768648e-8
_TAN_PI_8 = 0.41421356237309503


def sincos(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(sin x, cos x)`` for float32 ``x``, sharing one argument reduction."""
    j = jnp.floor(x * (2.0 / math.pi) + 0.5)  # the nearest quadrant (floor lowers everywhere)
    r = ((x - j * _PIO2_A) - j * _PIO2_B) - j * _PIO2_C  # |r| <= pi/4
    r2 = r * r
    s = r + r * r2 * ((-1.9515295891e-4 * r2 + 8.3321608736e-3) * r2 - 1.6666654611e-1)
    c = 1.0 - 0.5 * r2 + r2 * r2 * ((2.443315711809948e-5 * r2 - 1.388731625493765e-3) * r2 + 4.166664568298827e-2)
    quadrant = j.astype(jnp.int32) & 3  # NaN converts to some integer; s and c are NaN anyway
    swap = (quadrant & 1) == 1
    sin = jnp.where(swap, c, s)
    cos = jnp.where(swap, s, c)
    sin = jnp.where(quadrant >= 2, -sin, sin)
    cos = jnp.where((quadrant == 1) | (quadrant == 2), -cos, cos)
    return sin, cos


def atan2(y: jax.Array, x: jax.Array) -> jax.Array:
    """The angle of ``(x, y)`` in [-pi, pi], as ``jnp.arctan2`` for finite inputs (zeros of
    either sign read as positive)."""
    ax, ay = jnp.abs(x), jnp.abs(y)
    steep = ay > ax
    num, den = jnp.where(steep, ax, ay), jnp.where(steep, ay, ax)
    t = num / jnp.where(den == 0, 1.0, den)  # in [0, 1]; 0 at the origin
    shifted = t > _TAN_PI_8
    u = jnp.where(shifted, (t - 1.0) / (t + 1.0), t)  # |u| <= tan(pi/8)
    z = u * u
    a = u + u * z * (((8.05374449538e-2 * z - 1.38776856032e-1) * z + 1.99777106478e-1) * z - 3.33329491539e-1)
    a = jnp.where(shifted, a + math.pi / 4, a)  # atan(num / den) in [0, pi/4]
    a = jnp.where(steep, math.pi / 2 - a, a)  # atan(|y| / |x|) in [0, pi/2]
    a = jnp.where(x < 0, math.pi - a, a)
    return jnp.where(y < 0, -a, a)
