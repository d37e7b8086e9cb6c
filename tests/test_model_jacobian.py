"""Eq. (1), eq. (2), ^Si T_G and the EKF's H = ∂h/∂x, checked against independent computations.

H is compared with Richardson-extrapolated central differences of h, within their estimated
error (tests/fd_check.py), at a thousand random valid points (random sensor pose, calibration,
cylinder and state inside the model's domain, up to 0.99 r off the line of sight).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from fd_check import check_jacobian
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from psn_daemon.config.types import SensorConfig
from psn_daemon.model.geometry import sensor_frame, theta_d
from psn_daemon.model.layouts import fan_config
from psn_daemon.model.measurement import SensorArray, measure
from psn_daemon.model.sensor import sensor_response, sensor_response_partials

ARR4 = SensorArray.from_config(fan_config(4))


@st.composite
def valid_points(draw: st.DrawFn) -> tuple[SensorArray, np.ndarray]:
    """A state and 10 sensors placed so that each sees the cylinder inside eqs. (1)/(2)'s
    domain (|u| < 0.99 r, beta3 |theta| below 95 % of 90°, d + beta4 > 1 mm), with random
    poses and calibrations."""
    r = draw(st.floats(5.0, 80.0))
    lam = draw(st.floats(0.05, 3.0))
    x = np.array([draw(st.floats(-100, 100)), draw(st.floats(-500, 500)),
                  draw(st.floats(-100, 200)), draw(st.floats(-500, 500)), lam])
    sx, sy, ca, sa, beta = [], [], [], [], []
    for _ in range(10):
        alpha = draw(st.floats(-math.pi, math.pi))
        b = (draw(st.floats(1e4, 1e6)), draw(st.floats(0.5, 3.0)), draw(st.floats(0.0, 1.5)),
             draw(st.floats(-5.0, 20.0)))
        # lateral offset u = r sin(theta), within eq. (2)'s and eq. (1)'s angular domains
        th_max = min(math.asin(0.99), 0.95 * 0.5 * math.pi / b[2]) if b[2] > 0 else \
            math.asin(0.99)
        u = r * math.sin(draw(st.floats(-1.0, 1.0)) * th_max)
        d = draw(st.floats(max(2.0, 1.0 - b[3]), 200.0))   # surface distance, d + beta4 >= 1
        w = d + math.sqrt(r * r - u * u)
        # Face centre = object centre - w * line of sight - u * (line of sight turned 90°).
        c, s = math.cos(alpha), math.sin(alpha)
        sx.append(x[0] - w * c + u * s)
        sy.append(x[2] - w * s - u * c)
        ca.append(c)
        sa.append(s)
        beta.append(b)
    arr = SensorArray(names=tuple(f"s{i}" for i in range(10)), sx=np.array(sx), sy=np.array(sy),
                      cos_a=np.array(ca), sin_a=np.array(sa), beta=np.array(beta), radius=r)
    return arr, x


def _h_of(arr: SensorArray) -> Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]:
    def h_of(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        m = measure(x, arr)
        return m.h, m.valid
    return h_of


@given(valid_points())
@settings(max_examples=100, deadline=None)
def test_jacobian_matches_central_differences(pt: tuple[SensorArray, np.ndarray]) -> None:
    """1000 random (sensor, state) points per run: 100 examples of 10 sensors, every entry
    checked (these points lie where the differences resolve the curvature)."""
    arr, x = pt
    meas = measure(x, arr)
    assert meas.valid.all()
    chk = check_jacobian(_h_of(arr), x, meas.H, (0, 2, 4), (1e-3, 1e-3, 1e-3),
                         (200.0, 200.0, 1.0))
    assert chk.checked.all() and chk.passed, (chk.err, chk.bound)
    assert (meas.H[:, 1] == 0.0).all() and (meas.H[:, 3] == 0.0).all()   # no velocity in h
    # the bound is tight: a 1e-3 error in any non-negligible entry would show
    big = np.abs(chk.ref) > 1e-3 * np.abs(chk.ref).max(axis=1, keepdims=True)
    assert (chk.bound[big] < 1e-4 * np.abs(chk.ref[big])).all()


@given(st.floats(0.0, 300.0), st.floats(-1.4, 1.4), st.floats(0.05, 3.0), st.floats(1e4, 1e6),
       st.floats(0.5, 3.0), st.floats(0.0, 1.5), st.floats(-5.0, 20.0))
@settings(max_examples=200, deadline=None)
def test_eq1_partials_match_differences(d, th, lam, b1, b2, b3, b4) -> None:
    assume(d + b4 > 1.0)
    h, p = sensor_response_partials(d, th, lam, b1, b2, b3, b4)
    assert np.isclose(h, lam * b1 / (d + b4) ** b2 * math.cos(b3 * th), rtol=1e-12)
    args = [d, th, lam, b1, b2, b3, b4]
    for k, name in enumerate(("d", "theta", "lam", "beta1", "beta2", "beta3", "beta4")):
        e = 1e-6 * max(1.0, abs(args[k]))
        a_p, a_m = list(args), list(args)
        a_p[k] += e
        a_m[k] -= e
        fd = (sensor_response(*a_p) - sensor_response(*a_m)) / (2 * e)
        assert np.isclose(getattr(p, name), fd, rtol=1e-5, atol=1e-7 * abs(h) + 1e-12), name


def test_eq2_known_values() -> None:
    r = 32.75
    theta, d = theta_d(0.0, 100.0, r)
    assert theta == 0.0 and d == 100.0 - r                    # head-on
    theta, d = theta_d(r / 2, 100.0, r)
    assert math.isclose(theta, math.pi / 6) and math.isclose(d, 100.0 - r * math.cos(math.pi / 6))


def test_transform_matches_sensor_frame() -> None:
    rng = np.random.default_rng(0)
    for _ in range(100):
        s = SensorConfig(name="s", x=rng.uniform(-50, 50), y=rng.uniform(-50, 50),
                         alpha=rng.uniform(-math.pi, math.pi), beta=(1e5, 2, 1, 5), noise_var=1)
        q = rng.uniform(-100, 100, 2)
        u, w = sensor_frame(q[0], q[1], s.x, s.y, math.cos(s.alpha), math.sin(s.alpha))
        uw = s.transform() @ np.array([q[0], q[1], 1.0])
        assert np.allclose(uw, [u, w, 1.0])
    # A point straight ahead on the line of sight has u = 0 and w = its range.
    s = SensorConfig(name="s", x=10.0, y=0.0, alpha=math.radians(75), beta=(1e5, 2, 1, 5),
                     noise_var=1)
    p = np.array([10 + 50 * math.cos(s.alpha), 50 * math.sin(s.alpha), 1.0])
    assert np.allclose(s.transform() @ p, [0.0, 50.0, 1.0])


@given(st.floats(allow_nan=True, allow_infinity=True), st.floats(allow_nan=True, allow_infinity=True),
       st.floats(allow_nan=True, allow_infinity=True))
@settings(max_examples=200, deadline=None)
def test_measure_never_returns_non_finite(q1: float, q2: float, lam: float) -> None:
    arr = ARR4
    meas = measure(np.array([q1, 0.0, q2, 0.0, lam]), arr)
    assert np.isfinite(meas.h).all() and np.isfinite(meas.H).all()
    assert (meas.h[~meas.valid] == 0).all() and (meas.H[~meas.valid] == 0).all()


def test_out_of_model_boundaries() -> None:
    cfg = fan_config(1)
    arr = SensorArray.from_config(cfg)        # one sensor at the origin looking along +y
    r = cfg.object.radius
    b4 = cfg.sensors[0].beta[3]
    assert measure(np.array([0.0, 0, 80.0, 0, 1.0]), arr).valid[0]
    assert not measure(np.array([r + 1e-9, 0, 80.0, 0, 1.0]), arr).valid[0]   # |u| >= r
    assert not measure(np.array([-r - 1, 0, 80.0, 0, 1.0]), arr).valid[0]
    assert not measure(np.array([0.0, 0, r - b4, 0, 1.0]), arr).valid[0]    # d + b4 = 0
    assert measure(np.array([0.0, 0, r - b4 + 0.5, 0, 1.0]), arr).valid[0]
