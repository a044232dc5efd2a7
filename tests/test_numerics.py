"""``ceda.numerics``: the world's exp is accurate and gives the same bits on every kernel path."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ceda.numerics import LIMIT, exp, logistic
from tests.kernel_paths import numpy_dispatched

pytestmark = pytest.mark.float_kernels


@settings(max_examples=300, deadline=None)
@given(st.floats(-LIMIT, LIMIT, allow_nan=False))
def test_exp_is_within_one_unit_in_the_last_place(x):
    want = math.exp(x)
    got = float(exp(np.array([x]))[0])
    assert abs(got - want) <= math.ulp(want), (x, got, want)


def test_exp_clips_and_keeps_exact_points():
    y = exp(np.array([0.0, -1e4, 1e4, -LIMIT, LIMIT]))
    assert y[0] == 1.0
    assert y[1] == y[3] == exp(np.array([-LIMIT]))[0] > 0.0
    assert y[2] == y[4] and np.isfinite(y[2])
    s = logistic(np.linspace(-800, 800, 101))
    assert ((s > 0) | (s == 0)).all() and (s <= 1).all() and (np.diff(s) <= 0).all()


_PROBE = (
    "import numpy as np, sys; from ceda.numerics import exp; "
    "x = np.random.default_rng(0).uniform(-60, 60, 200_000); "
    "sys.stdout.write((exp(x).tobytes() + np.exp(x.astype(np.float32)).tobytes()).hex())"
)


def _probe(env: dict[str, str]) -> tuple[str, str]:
    out = subprocess.run(
        [sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, check=True
    ).stdout
    cut = 200_000 * 8 * 2  # hex digits of the float64 part
    return out[:cut], out[cut:]


def test_exp_has_the_same_bits_with_numpys_simd_kernels_turned_off():
    """Run once with NumPy's run-time SIMD kernels and once with them disabled
    (``NPY_DISABLE_CPU_FEATURES``): :func:`exp` gives the same bits. NumPy's own float32
    ``exp`` is the control: on the CPUs measured the same probe sees it change."""
    found = numpy_dispatched()
    if not found:
        pytest.skip("this CPU runs no NumPy SIMD kernel beyond the baseline")
    base = {k: v for k, v in os.environ.items() if k != "NPY_DISABLE_CPU_FEATURES"}
    ours_simd, theirs_simd = _probe(base)
    ours_off, theirs_off = _probe({**base, "NPY_DISABLE_CPU_FEATURES": " ".join(found)})
    assert ours_simd == ours_off
    if theirs_simd == theirs_off:
        warnings.warn("np.exp(float32) gave the same bits on both paths here", stacklevel=1)
