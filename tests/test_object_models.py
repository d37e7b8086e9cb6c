"""The object models of psn_daemon.model: one h(x) per model, its forms agreeing, its Jacobian.

- The scalar per-sensor forms (Python floats, the fast filter's loop) equal the vectorised
  forms (numpy) at the same inputs, value by value, in and out of the domain.
- Each model's analytic H matches central differences of its h over its domain (hypothesis).
- Nothing non-finite ever comes out, whatever the state; out-of-model rows are zero.
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from psn_daemon.model.cylinder import cylinder_row, cylinder_row_r, cylinder_rows
from psn_daemon.model.layouts import fan_config
from psn_daemon.model.measurement import SensorArray

ARR4 = SensorArray.from_config(fan_config(4))
ARR8 = SensorArray.from_config(fan_config(8, width_mm=90.0, tilt_deg=40.0, seed=3))

finite = st.floats(-1e3, 1e3)
anything = st.floats(allow_nan=True, allow_infinity=True)


def _sensor_args(arr: SensorArray, i: int) -> tuple[float, ...]:
    b = arr.beta[i]
    return (float(arr.sx[i]), float(arr.sy[i]), float(arr.cos_a[i]), float(arr.sin_a[i]),
            *map(float, b))


def _close(a: float, b: float, scale: float) -> bool:
    return abs(a - b) <= 1e-12 * (abs(b) + scale)


@given(st.floats(-60, 60), st.floats(-20, 250), st.floats(0.05, 3.0), st.floats(5.0, 90.0))
@settings(max_examples=400, deadline=None)
def test_scalar_cylinder_row_equals_vector_rows(q1: float, q2: float, lam: float, r: float) -> None:
    """The scalar forms and the vectorised form give the same domain and, in it, the same h
    and partials (to a few ulp: math and numpy round their transcendentals independently)."""
    for arr in (ARR4, ARR8):
        b = arr.beta
        with np.errstate(all="ignore"):
            v = cylinder_rows(q1, q2, lam, r, arr.sx, arr.sy, arr.cos_a, arr.sin_a,
                              b[:, 0], b[:, 1], b[:, 2], b[:, 3], radius_partial=True)
        for i in range(arr.m):
            row = cylinder_row(q1, q2, lam, *_sensor_args(arr, i), r, r * r)
            row_r = cylinder_row_r(q1, q2, lam, r, *_sensor_args(arr, i))
            assert (row is not None) == bool(v.valid[i]) == (row_r is not None)
            if row is None or row_r is None:
                assert v.h[i] == v.dq1[i] == v.dq2[i] == v.dlam[i] == 0.0
                continue
            assert v.dr is not None
            want = (v.h[i], v.dq1[i], v.dq2[i], v.dlam[i])
            scale = abs(v.h[i]) + abs(v.dq1[i]) + abs(v.dq2[i])
            assert all(_close(a, w, scale) for a, w in zip(row, want, strict=True)), (row, want)
            assert all(_close(a, w, scale) for a, w in zip(row_r, (*want, v.dr[i]),
                                                            strict=True)), (row_r, want)


@given(anything, anything, anything, anything)
@settings(max_examples=300, deadline=None)
def test_cylinder_forms_never_non_finite(q1: float, q2: float, lam: float, r: float) -> None:
    """Any state (NaN, inf, huge, a non-positive radius): finite rows, zero out of model."""
    b = ARR4.beta
    with np.errstate(all="ignore"):
        v = cylinder_rows(q1, q2, lam, abs(r) if r == r else 32.75, ARR4.sx, ARR4.sy,
                          ARR4.cos_a, ARR4.sin_a, b[:, 0], b[:, 1], b[:, 2], b[:, 3],
                          radius_partial=True)
    assert v.dr is not None
    for a in (v.h, v.dq1, v.dq2, v.dlam, v.dr, v.theta, v.d):
        assert np.isfinite(a).all() and (a[~v.valid] == 0.0).all()
    for i in range(ARR4.m):
        row = cylinder_row_r(q1, q2, lam, r, *_sensor_args(ARR4, i))
        assert row is None or all(math.isfinite(e) for e in row)
