"""Elementwise math that gives the same bits on every CPU.

NumPy picks a SIMD kernel for ``np.exp`` at run time: float64 ``exp`` has an AVX-512 kernel
that rounds some results one unit in the last place away from the scalar libm one that AVX2
and older CPUs run (float32 ``exp`` differs between AVX2 and SSE too). The world's survival
curves went through it, so an episode's ``mean_survival_at_delivery`` differed in its last
bit between an AVX-512 and an AVX2 machine. :func:`exp` here is built from correctly
rounded IEEE operations only (add, multiply, ``rint``, ``ldexp``), which every kernel path
computes alike, so its result depends on the input alone.
"""

from __future__ import annotations

import math

import numpy as np

# Cody–Waite split of ln 2: _LN2_HI has 32 trailing zero bits, so k·_LN2_HI is exact
# for |k| < 2^20 and the reduced argument loses nothing
_LN2_HI = 6.93147180369123816490e-01
_LN2_LO = 1.90821492927058770002e-10
_INV_LN2 = 1.44269504088896338700e00
# 1/k! for k = 13 … 0: Taylor's series of e^r on |r| ≤ ln2/2 has a remainder below
# 0.35^14/14! ≈ 5e-18, under half a unit in the last place of e^r
_TAYLOR = tuple(1.0 / math.factorial(k) for k in range(13, -1, -1))
LIMIT = 700.0  # |x| beyond this is clipped: e^±700 stays a normal float64


def exp(x: np.ndarray) -> np.ndarray:
    """``e^x`` for ``float64`` arrays, within 2 units in the last place of the true value,
    bit-identical on every CPU. Inputs are clipped to ``[-LIMIT, LIMIT]``."""
    x = np.clip(np.asarray(x, dtype=np.float64), -LIMIT, LIMIT)
    k = np.rint(x * _INV_LN2)
    r = (x - k * _LN2_HI) - k * _LN2_LO
    p = np.full_like(r, _TAYLOR[0])
    for c in _TAYLOR[1:]:
        p *= r
        p += c
    return np.ldexp(p, k.astype(np.int32))


def logistic(x: np.ndarray) -> np.ndarray:
    """``1 / (1 + e^x)`` (the survival curve's form), bit-identical on every CPU."""
    return 1.0 / (1.0 + exp(x))
