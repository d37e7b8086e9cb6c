"""The object models of psn_daemon.model: one h(x) per model, its forms agreeing, its Jacobian.

- The scalar per-sensor forms (Python floats, the fast filter's loop) equal the vectorised
  forms (numpy) at the same inputs, value by value, in and out of the domain.
- Each model's analytic H matches Richardson-extrapolated central differences of its h within
  their estimated error (tests/fd_check.py) over its domain, grazing incidence included, on a
  seeded sweep and where hypothesis looks; a wrong H is caught.
- Nothing non-finite ever comes out, whatever the state; out-of-model rows are zero; eq. (1)'s
  angular domain (``cos(beta3 theta) > 0``) bounds every model's, in every form.
- The config's ``object:`` section builds each model, and its errors name the key.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
from fd_check import FdCheck, check_jacobian
from hypothesis import given, settings
from hypothesis import strategies as st

from psn_daemon.model.cylinder import cylinder_row, cylinder_row_r, cylinder_rows
from psn_daemon.model.layouts import fan_config
from psn_daemon.model.measurement import SensorArray
from psn_daemon.model.objects import (
    MODEL_KINDS,
    Corner,
    Cylinder,
    CylinderRadius,
    Plane,
    object_model,
)
from psn_daemon.model.plane import plane_rows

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
@settings(max_examples=200, deadline=None)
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


# -- the object models: H against central differences, domain, scalar form = vector form ---

def _random_array(draw: st.DrawFn, m: int = 8) -> SensorArray:
    sx, sy, ca, sa, beta = [], [], [], [], []
    for i in range(m):
        alpha = math.pi / 2 + draw(st.floats(-0.7, 0.7))
        sx.append(-45.0 + 90.0 * i / (m - 1) + draw(st.floats(-3.0, 3.0)))
        sy.append(draw(st.floats(-5.0, 5.0)))
        ca.append(math.cos(alpha))
        sa.append(math.sin(alpha))
        beta.append((draw(st.floats(1e4, 1e6)), draw(st.floats(0.5, 3.0)),
                     draw(st.floats(0.0, 1.3)), draw(st.floats(0.5, 20.0))))
    return SensorArray(names=tuple(f"s{i}" for i in range(m)), sx=np.array(sx),
                       sy=np.array(sy), cos_a=np.array(ca), sin_a=np.array(sa),
                       beta=np.array(beta), radius=32.75)


@st.composite
def model_points(draw: st.DrawFn) -> tuple[object, SensorArray, np.ndarray]:
    """A model, a random 8-sensor layout across the palm and a state in front of it."""
    kind = draw(st.sampled_from(("cylinder", "cylinder_radius", "plane", "corner")))
    arr = _random_array(draw)
    lam = draw(st.floats(0.05, 3.0))
    if kind == "plane":
        phi = math.pi / 2 + draw(st.floats(-1.0, 1.0))
        rho = draw(st.floats(15.0, 200.0))
        x = np.array([rho * math.cos(phi), draw(st.floats(-500, 500)), rho * math.sin(phi),
                      draw(st.floats(-500, 500)), lam])
        return Plane(theta_max_deg=draw(st.floats(30.0, 80.0))), arr, x
    if kind == "corner":
        x = np.array([draw(st.floats(-40, 40)), draw(st.floats(-500, 500)),
                      draw(st.floats(20.0, 200.0)), draw(st.floats(-500, 500)), lam,
                      math.pi / 2 + draw(st.floats(-0.6, 0.6))])
        return Corner(corner_angle_deg=draw(st.floats(60.0, 150.0)),
                      theta_max_deg=draw(st.floats(40.0, 80.0))), arr, x
    r = draw(st.floats(10.0, 80.0))
    x = np.array([draw(st.floats(-60, 60)), draw(st.floats(-500, 500)),
                  draw(st.floats(r + 15.0, r + 200.0)), draw(st.floats(-500, 500)), lam])
    if kind == "cylinder":
        return Cylinder(radius=r), arr, x
    return CylinderRadius(), arr, np.append(x, r)


#: finite-difference step and rounding scale per state (tests/fd_check.py): mm for the lengths,
#: lambda dimensionless, the corner's orientation in rad (1e-4 rad moves a face 10 µm at 100 mm)
FD_STEP = {"q1": (1e-3, 200.0), "q2": (1e-3, 200.0), "r": (1e-3, 200.0),
           "lambda": (1e-3, 1.0), "psi": (1e-4, 1.0)}


def model_check(model: object, arr: SensorArray, x: np.ndarray) -> tuple[FdCheck, object]:
    """The model's analytic H at ``x`` against its own h (tests/fd_check.py), over h_cols."""
    def h_of(xx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        m = model.measure(xx, arr)
        return m.h, m.valid

    meas = model.measure(x, arr)
    names = [model.state_names[j] for j in model.h_cols]
    return check_jacobian(h_of, x, meas.H, model.h_cols, [FD_STEP[n][0] for n in names],
                          [FD_STEP[n][1] for n in names]), meas


def _rng_array(rng: np.random.Generator, m: int = 8, b3_max: float = 1.3) -> SensorArray:
    """:func:`_random_array` drawn from a numpy generator (the seeded sweep below)."""
    alpha = math.pi / 2 + rng.uniform(-0.7, 0.7, m)
    beta = np.column_stack([rng.uniform(1e4, 1e6, m), rng.uniform(0.5, 3.0, m),
                            rng.uniform(0.0, b3_max, m), rng.uniform(0.5, 20.0, m)])
    return SensorArray(names=tuple(f"s{i}" for i in range(m)),
                       sx=-45.0 + 90.0 * np.arange(m) / (m - 1) + rng.uniform(-3, 3, m),
                       sy=rng.uniform(-5.0, 5.0, m), cos_a=np.cos(alpha), sin_a=np.sin(alpha),
                       beta=beta, radius=32.75)


def _grazing_array(rng: np.random.Generator, x: np.ndarray, r: float, m: int = 8
                   ) -> tuple[SensorArray, np.ndarray]:
    """Sensors that see the cylinder at ``x`` near grazing incidence: ``1 - |u|/r`` from 1e-1
    down to 1e-7 (log-uniform), where ``dtheta/du`` grows without bound and a fixed-step
    difference's truncation with it; ``beta3 <= 1`` so eq. (1)'s angular domain reaches the
    edge. Returns the array and each sensor's ``|u| / r``."""
    alpha = rng.uniform(-math.pi, math.pi, m)
    frac = 1.0 - 10.0 ** rng.uniform(-7.0, -1.0, m)
    u = frac * r * rng.choice([-1.0, 1.0], m)
    d = rng.uniform(5.0, 150.0, m)
    w = d + np.sqrt(r * r - u * u)
    c, s_ = np.cos(alpha), np.sin(alpha)
    beta = np.column_stack([rng.uniform(1e4, 1e6, m), rng.uniform(0.5, 3.0, m),
                            rng.uniform(0.0, 1.0, m), rng.uniform(0.5, 20.0, m)])
    return SensorArray(names=tuple(f"s{i}" for i in range(m)), sx=x[0] - w * c + u * s_,
                       sy=x[2] - w * s_ - u * c, cos_a=c, sin_a=s_, beta=beta,
                       radius=r), frac


def _rng_point(rng: np.random.Generator, kind: str) -> tuple[object, SensorArray, np.ndarray]:
    """:func:`model_points` drawn from a numpy generator."""
    arr = _rng_array(rng)
    lam = rng.uniform(0.05, 3.0)
    vel = rng.uniform(-500, 500, 2)
    if kind == "plane":
        phi = math.pi / 2 + rng.uniform(-1.0, 1.0)
        rho = rng.uniform(15.0, 200.0)
        x = np.array([rho * math.cos(phi), vel[0], rho * math.sin(phi), vel[1], lam])
        return Plane(theta_max_deg=rng.uniform(30.0, 80.0)), arr, x
    if kind == "corner":
        x = np.array([rng.uniform(-40, 40), vel[0], rng.uniform(20, 200), vel[1], lam,
                      math.pi / 2 + rng.uniform(-0.6, 0.6)])
        return Corner(corner_angle_deg=rng.uniform(60.0, 150.0),
                      theta_max_deg=rng.uniform(40.0, 80.0)), arr, x
    r = rng.uniform(10.0, 80.0)
    x = np.array([rng.uniform(-60, 60), vel[0], rng.uniform(r + 15, r + 200), vel[1], lam])
    if kind == "grazing":
        arr, _ = _grazing_array(rng, x, r)
        return (Cylinder(radius=r), arr, x) if rng.random() < 0.5 else \
            (CylinderRadius(), arr, np.append(x, r))
    return (Cylinder(radius=r), arr, x) if kind == "cylinder" else \
        (CylinderRadius(), arr, np.append(x, r))


SWEEP_KINDS = ("cylinder", "cylinder_radius", "plane", "corner", "grazing")


@functools.cache
def _sweep() -> list[tuple[str, object, SensorArray, np.ndarray, FdCheck, object]]:
    """120 seeded points of each kind (grazing: cylinders seen near their edge)."""
    rng = np.random.default_rng(20240518)
    out = []
    for kind in SWEEP_KINDS:
        for _ in range(120):
            model, arr, x = _rng_point(rng, kind)
            chk, meas = model_check(model, arr, x)
            out.append((kind, model, arr, x, chk, meas))
    return out


def test_model_jacobians_match_central_differences() -> None:
    """Each model's analytic H within the estimated finite-difference error of its own h, at
    every sensor in its domain, over the seeded sweep (grazing cylinders included); no
    velocity column; h positive wherever in model (eq. (1)'s domain, beta3 up to 1.3)."""
    for _kind, model, arr, x, chk, meas in _sweep():
        assert meas.H.shape == (arr.m, model.n_state)
        assert chk.passed, (model, x, np.argwhere(chk.failed), chk.err[chk.failed],
                            chk.bound[chk.failed])
        assert (meas.H[:, 1] == 0.0).all() and (meas.H[:, 3] == 0.0).all()
        assert set(np.flatnonzero(np.abs(meas.H).sum(axis=0))) <= set(model.h_cols)
        assert (meas.h[meas.valid] > 0.0).all()


@given(model_points())
@settings(max_examples=60, deadline=None)
def test_model_jacobians_hypothesis(pt: tuple) -> None:
    """The same check where hypothesis looks for trouble (domain edges, extreme betas)."""
    model, arr, x = pt
    chk, _ = model_check(model, arr, x)
    assert chk.passed, (model, x, np.argwhere(chk.failed), chk.err[chk.failed],
                        chk.bound[chk.failed])


def _sweep_entries(grazing: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Over the sweep's checked entries whose derivative is not negligible (above 1e-3 of the
    row's largest): ``|H|``, the bound, and ``|H - R|`` as arrays, for the grazing points or
    the others."""
    h, bound, err = [], [], []
    for kind, model, _arr, _x, chk, meas in _sweep():
        if (kind == "grazing") != grazing:
            continue
        Hc = meas.H[:, list(model.h_cols)]
        use = chk.checked & (np.abs(Hc) > 1e-3 * np.abs(Hc).max(axis=1, keepdims=True))
        h.append(np.abs(Hc)[use])
        bound.append(chk.bound[use])
        err.append(chk.err[use])
    return np.concatenate(h), np.concatenate(bound), np.concatenate(err)


def test_jacobian_checks_were_made() -> None:
    """The check is no formality: every in-model entry is checked away from grazing incidence,
    where the bound is tight (below 1e-6 of the derivative for 95 % of entries, 1e-4 for all,
    so an error of 1e-3 in H shows at every one); at grazing incidence most geometric entries
    are checked, down to where the stencil (1e-3 mm, 6e-5 mm) no longer resolves the
    curvature, some hundreds with ``|u| > 0.999 r``."""
    n_in, n_checked, grazing = 0, 0, 0
    for kind, model, _arr, x, chk, meas in _sweep():
        if kind == "grazing":
            r = float(x[5]) if model.n_state == 6 else model.radius
            edge = np.abs(meas.u) > 0.999 * r
            geometric = [k for k, j in enumerate(model.h_cols)
                         if model.state_names[j] != "lambda"]
            grazing += int((edge[:, None] & chk.checked[:, geometric]).sum())
        else:
            n_in += int(meas.valid.sum()) * len(model.h_cols)
            n_checked += int(chk.checked.sum())
    assert n_checked == n_in, (n_checked, n_in)
    assert grazing >= 300, grazing
    h, bound, _ = _sweep_entries(grazing=False)
    rel = bound / h
    assert np.quantile(rel, 0.95) < 1e-6 and rel.max() < 1e-4, np.quantile(rel, [0.5, 0.95, 1])


@pytest.mark.parametrize("fault", ["sign", "rel1e-3"])
def test_wrong_jacobian_is_caught(fault: str) -> None:
    """The check catches a wrong H (a column sign-flipped, or 1e-3 too large): at every
    checked, non-negligible entry away from grazing incidence, and at 90 % of those at grazing
    incidence (where rounding, amplified by ``dtheta/du``, leaves some entries a looser bound)."""
    for grazing, share in ((False, 1.0), (True, 0.9)):
        h, bound, err = _sweep_entries(grazing)
        # H' - R = (H - R) + (H' - H); the check flags |H' - R| > bound
        shift = 2.0 * h if fault == "sign" else 1e-3 * h
        caught = np.maximum(shift - err, 0.0) > bound
        assert h.size >= 1000 and caught.mean() >= share, (grazing, h.size, caught.mean())


def _assert_scalar_equals_vector(model: object, arr: SensorArray, x: np.ndarray,
                                 meas: object) -> None:
    row = model.scalar_row
    for i in range(arr.m):
        if model.n_state == 6:
            got = row(x[0], x[2], x[4], x[5], *_sensor_args(arr, i), *model.scalar_consts)
        else:
            got = row(x[0], x[2], x[4], *_sensor_args(arr, i), *model.scalar_consts)
        assert (got is not None) == bool(meas.valid[i]), (model, i)
        if got is None:
            continue
        want = (meas.h[i], *meas.H[i, list(model.h_cols)])
        scale = abs(meas.h[i]) + float(np.abs(meas.H[i]).sum())
        assert all(_close(a, w, 4 * scale) for a, w in zip(got, want, strict=True)), (got, want)


@given(model_points())
@settings(max_examples=150, deadline=None)
def test_scalar_rows_equal_vector_measure(pt: tuple) -> None:
    """Each model's scalar form (the fast filter's) gives its vectorised h and H and domain."""
    model, arr, x = pt
    _assert_scalar_equals_vector(model, arr, x, model.measure(x, arr))


def test_scalar_rows_equal_vector_measure_sweep() -> None:
    """The same over the seeded sweep (grazing cylinders and beta3 up to 1.3 included)."""
    for _kind, model, arr, x, _chk, meas in _sweep():
        _assert_scalar_equals_vector(model, arr, x, meas)


def test_models_cover_their_states() -> None:
    """In front of the psn4-like fan, each model sees the object with most sensors."""
    x5 = np.array([0.0, 0.0, 80.0, 0.0, 1.0])
    for model, x in ((Cylinder(32.75), x5), (CylinderRadius(), np.append(x5, 20.0)),
                     (Plane(), x5), (Corner(), np.append(x5, math.pi / 2))):
        meas = model.measure(x, ARR4)
        assert meas.valid.sum() >= 3, model
        assert (meas.h[meas.valid] > 0).all()


def test_plane_geometry_known_values() -> None:
    """A surface 57 mm ahead of a sensor at G looking along +y: d = 57, theta = 0; turned by
    30°, the line of sight meets it at 57 / cos 30° and theta = -30° (signed, alpha - phi)."""
    s = (0.0, 0.0, 0.0, 1.0)                    # sx, sy, cos a, sin a
    p = plane_rows(0.0, 57.0, 1.0, math.cos(math.radians(65)), *(np.array([v]) for v in s),
                   np.array([1e5]), np.array([2.0]), np.array([1.0]), np.array([5.0]))
    assert p.valid[0] and p.d[0] == 57.0 and p.theta[0] == 0.0
    phi = math.radians(120.0)
    x = 57.0 * math.cos(phi), 57.0 * math.sin(phi)
    p = plane_rows(*x, 1.0, math.cos(math.radians(65)), *(np.array([v]) for v in s),
                   np.array([1e5]), np.array([2.0]), np.array([1.0]), np.array([5.0]))
    assert math.isclose(p.d[0], 57.0 / math.cos(math.radians(30)))
    assert math.isclose(p.theta[0], math.radians(-30.0))


def test_plane_domain_edges() -> None:
    """Out of model beyond theta_max, through G, and where eq. (1) is undefined."""
    one = SensorArray(names=("s",), sx=np.array([0.0]), sy=np.array([0.0]),
                      cos_a=np.array([0.0]), sin_a=np.array([1.0]),
                      beta=np.array([[1e5, 2.0, 1.0, 5.0]]), radius=32.75)
    pl = Plane(theta_max_deg=60.0)
    for deg, inside in ((59.0, True), (61.0, False), (-59.0, True), (-61.0, False)):
        phi = math.radians(90.0 - deg)
        x = np.array([50 * math.cos(phi), 0, 50 * math.sin(phi), 0, 1.0])
        assert bool(pl.measure(x, one).valid[0]) is inside, deg
    assert not pl.measure(np.array([0.0, 0, 0.5, 0, 1.0]), one).valid[0]       # rho < 1 mm
    assert not pl.measure(np.array([0.0, 0, -20.0, 0, 1.0]), one).valid[0]     # faces away
    assert pl.measure(np.array([0.0, 0, 1.5, 0, 1.0]), one).valid[0]           # d + b4 > 0


def test_corner_geometry_known_values() -> None:
    """A box edge 60 mm ahead pointing at the palm: a sensor 20 mm to its right looking along
    +y meets the right face (at 45°) 20 mm further back, at 45° incidence; one looking at the
    edge itself is out of model (within the margin), and so is the left face from the right
    when turned away."""
    c = Corner()
    one = lambda x: SensorArray(names=("s",), sx=np.array([x]), sy=np.array([0.0]),  # noqa: E731
                                cos_a=np.array([0.0]), sin_a=np.array([1.0]),
                                beta=np.array([[1e5, 2.0, 1.0, 5.0]]), radius=32.75)
    x = np.array([0.0, 0, 60.0, 0, 1.0, math.pi / 2])
    m = c.measure(x, one(20.0))
    assert m.valid[0] and math.isclose(m.d[0], 80.0) and math.isclose(abs(m.theta[0]),
                                                                       math.pi / 4)
    m = c.measure(x, one(-20.0))
    assert m.valid[0] and math.isclose(m.d[0], 80.0)
    assert not c.measure(x, one(1.0)).valid[0]                  # 1 mm from the edge
    assert c.measure(x, one(3.0)).valid[0]                      # beyond the 3 mm margin


def _one_sensor(b3: float) -> SensorArray:
    """One sensor at G looking along +y, with eq. (1)'s ``beta3 = b3``."""
    return SensorArray(names=("s",), sx=np.array([0.0]), sy=np.array([0.0]),
                       cos_a=np.array([0.0]), sin_a=np.array([1.0]),
                       beta=np.array([[5e5, 2.0, b3, 5.8]]), radius=32.75)


def test_eq1_angular_domain() -> None:
    """Where a calibrated ``beta3 > 1`` turns ``cos(beta3 theta)`` negative (``|theta| >
    90° / beta3``), every model and every form of it puts the sensor out of model, so none
    predicts a negative signal (at the cylinder's grazing edge, theta = -90°, beta3 = 1.04,
    eq. (1) alone gives some -0.5 mV with dh/du near 3e8); just inside, it is in model with a
    small positive h."""
    from psn_daemon.model.measurement import measure
    from psn_daemon.model.sensor import in_domain

    assert in_domain([1.0, 1.0, -5.9], [0.0, math.radians(87.0), 0.0], 1.04, 5.8).tolist() == \
        [True, False, False]
    b3, r = 1.04, 32.75
    one = _one_sensor(b3)
    lim = 90.0 / b3
    args = _sensor_args(one, 0)
    for deg in (-89.999, -lim - 0.01, -lim + 0.01, 0.0, lim - 0.01, lim + 0.01, 89.0):
        inside = abs(deg) < lim
        q1 = -r * math.sin(math.radians(deg))          # u = -q1 for this sensor
        x = np.array([q1, 0.0, 90.0, 0.0, 1.0])
        with np.errstate(all="ignore"):
            v = cylinder_rows(q1, 90.0, 1.0, r, one.sx, one.sy, one.cos_a, one.sin_a,
                              *one.beta.T, radius_partial=True)
        forms = {
            "rows": bool(v.valid[0]),
            "row": cylinder_row(q1, 90.0, 1.0, *args, r, r * r) is not None,
            "row_r": cylinder_row_r(q1, 90.0, 1.0, r, *args) is not None,
            "Cylinder": bool(Cylinder(r).measure(x, one).valid[0]),
            # theta_max at 90°: only eq. (1)'s own domain binds
            "CylinderRadius": bool(CylinderRadius(theta_max_deg=90.0).measure(
                np.append(x, r), one).valid[0]),
            "measure": bool(measure(x, one).valid[0]),
        }
        assert all(f is inside for f in forms.values()), (deg, forms)
        if inside:
            assert v.h[0] > 0.0 and math.isclose(math.degrees(v.theta[0]), deg, abs_tol=1e-6)
        else:
            assert v.h[0] == v.dq1[0] == v.dq2[0] == 0.0
    # the flat surface and the corner, with theta_max beyond 90° / beta3
    b3 = 1.1
    one = _one_sensor(b3)
    lim = 90.0 / b3
    pl = Plane(theta_max_deg=85.0)
    co = Corner(theta_max_deg=85.0, corner_angle_deg=60.0)
    for deg in (lim - 0.05, lim + 0.05, -lim - 0.05):
        inside = abs(deg) < lim
        phi = math.radians(90.0 - deg)
        x = np.array([60 * math.cos(phi), 0, 60 * math.sin(phi), 0, 1.0])
        m = pl.measure(x, one)
        got = pl.scalar_row(x[0], x[2], 1.0, *_sensor_args(one, 0), *pl.scalar_consts)
        assert bool(m.valid[0]) is inside is (got is not None), ("plane", deg)
        # a corner with one face at the same incidence (theta = alpha - g_k - 180°, so face 1
        # at psi = -theta - beta - 180°, face 2 at psi = beta - theta), found with beta3 = 1
        # where eq. (1)'s angular domain does not bind
        found = 0
        for psi in (-math.radians(deg) - co.half_angle - math.pi,
                    co.half_angle - math.radians(deg)):
            for q1 in (-30.0, -10.0, 10.0, 30.0):
                xc = np.array([q1, 0.0, 60.0, 0.0, 1.0, psi])
                ref = co.measure(xc, _one_sensor(1.0))
                if not (ref.valid[0] and math.isclose(math.degrees(ref.theta[0]), deg,
                                                      abs_tol=1e-6)):
                    continue
                found += 1
                mc = co.measure(xc, one)
                gc = co.scalar_row(q1, 60.0, 1.0, psi, *_sensor_args(one, 0),
                                   *co.scalar_consts)
                assert bool(mc.valid[0]) is inside is (gc is not None), ("corner", deg, q1)
        assert found, deg


def test_cylinder_radius_theta_max() -> None:
    """The estimated-radius cylinder is out of model beyond ``theta_max_deg`` of incidence
    (``|u| >= r sin(theta_max)``) in every form, and in model just inside it; the paper's fixed
    cylinder keeps the circle's own limit there."""
    b3, r = 1.0, 40.0
    one = _one_sensor(b3)
    args = _sensor_args(one, 0)
    for tmax in (65.0, 50.0):
        cr = CylinderRadius(theta_max_deg=tmax)
        assert cr.scalar_consts[0] == pytest.approx(math.sin(math.radians(tmax)))
        for deg in (-tmax - 0.01, -tmax + 0.01, 0.0, tmax - 0.01, tmax + 0.01, 80.0):
            inside = abs(deg) < tmax
            q1 = -r * math.sin(math.radians(deg))          # u = -q1 for this sensor
            x = np.array([q1, 0.0, 90.0, 0.0, 1.0, r])
            with np.errstate(all="ignore"):
                v = cylinder_rows(q1, 90.0, 1.0, r, one.sx, one.sy, one.cos_a, one.sin_a,
                                  *one.beta.T, radius_partial=True, sin_max=cr.sin_max)
            m = cr.measure(x, one)
            forms = {
                "rows": bool(v.valid[0]),
                "row_r": cylinder_row_r(q1, 90.0, 1.0, r, *args, *cr.scalar_consts) is not None,
                "measure": bool(m.valid[0]),
            }
            assert all(f is inside for f in forms.values()), (tmax, deg, forms)
            if not inside:
                assert m.h[0] == 0.0 and not m.H[0].any()
            # the fixed cylinder: in model wherever the line of sight meets the circle
            assert bool(Cylinder(r).measure(x[:5], one).valid[0]), deg


def test_cylinder_radius_domain() -> None:
    """A non-positive or non-finite radius state is out of model for every sensor."""
    cr = CylinderRadius()
    for r in (0.0, -5.0, math.nan, math.inf):
        m = cr.measure(np.array([0.0, 0, 80.0, 0, 1.0, r]), ARR4)
        assert not m.valid.any() and (m.h == 0).all() and (m.H == 0).all()


@given(anything, anything, anything, anything,
       st.sampled_from(("cylinder", "cylinder_radius", "plane", "corner")))
@settings(max_examples=300, deadline=None)
def test_models_never_non_finite(q1: float, q2: float, lam: float, r: float, kind: str) -> None:
    model = {"cylinder": Cylinder(32.75), "cylinder_radius": CylinderRadius(),
             "plane": Plane(), "corner": Corner()}[kind]
    x = np.array([q1, 0.0, q2, 0.0, lam, r][: model.n_state])
    meas = model.measure(x, ARR8)
    for a in (meas.h, meas.H, meas.theta, meas.d):
        assert np.isfinite(a).all()
    assert (meas.h[~meas.valid] == 0).all() and (meas.H[~meas.valid] == 0).all()
    for i in range(ARR8.m):
        args = (q1, q2, lam, r) if model.n_state == 6 else (q1, q2, lam)
        got = model.scalar_row(*args, *_sensor_args(ARR8, i), *model.scalar_consts)
        assert got is None or all(math.isfinite(e) for e in got)


def test_object_model_from_config() -> None:
    """The config's object section names the model; the default is the fixed cylinder."""
    assert object_model(fan_config(4)) == Cylinder(32.75)
    assert set(MODEL_KINDS) == {"cylinder", "cylinder_radius", "plane", "corner"}


# -- the config's object section ------------------------------------------------------------

def _with_object(obj: dict) -> str:
    import yaml

    doc = yaml.safe_load(fan_config(4).text)
    doc["object"] = obj
    return yaml.safe_dump(doc, sort_keys=False)


def test_config_object_models() -> None:
    """Each model from its YAML keys, with the documented defaults; the old form unchanged."""
    from psn_daemon.config.loader import loads_config

    old = loads_config(_with_object({"radius": 32.75, "shape": "cylinder"})).object
    assert (old.model, old.radius, old.n_state) == ("cylinder", 32.75, 5)
    cr = loads_config(_with_object({"model": "cylinder_radius"})).object
    assert (cr.radius_range, cr.radius, cr.radius_sigma, cr.radius_psd, cr.n_state) == \
        ((10.0, 80.0), 45.0, 17.5, 1.0, 6)
    m = object_model(loads_config(_with_object(
        {"model": "cylinder_radius", "radius_range": [15, 60], "radius": 20.0,
         "radius_sigma": 5.0, "radius_psd": 0.5})))
    assert m == CylinderRadius(radius_range=(15.0, 60.0), radius0=20.0, radius_sigma=5.0,
                               radius_psd=0.5)
    cr2 = object_model(loads_config(_with_object(
        {"model": "cylinder_radius", "theta_max_deg": 60})))
    assert isinstance(cr2, CylinderRadius) and cr2.theta_max_deg == 60.0
    assert m.theta_max_deg == 65.0
    pl = loads_config(_with_object({"model": "plane", "theta_max_deg": 55}))
    assert object_model(pl) == Plane(theta_max_deg=55.0) and pl.object.n_state == 5
    co = loads_config(_with_object({"model": "corner", "corner_angle_deg": 100}))
    assert object_model(co) == Corner(corner_angle_deg=100.0) and co.object.n_state == 6


@pytest.mark.parametrize(("obj", "key", "words"), [
    ({"model": "sphere", "radius": 30}, "object.model", "expected one of cylinder"),
    ({"model": "cylinder"}, "object.radius", "missing required key"),
    ({"radius": 30, "radius_range": [10, 80]}, "object.radius_range",
     "only with model: cylinder_radius"),
    ({"model": "plane", "radius_psd": 1.0}, "object.radius_psd",
     "only with model: cylinder_radius"),
    ({"model": "cylinder", "theta_max_deg": 60}, "object.theta_max_deg",
     "only with model: cylinder_radius"),
    ({"model": "cylinder_radius", "radius_range": [80, 10]}, "object.radius_range",
     "smallest radius first"),
    ({"model": "cylinder_radius", "radius_range": [10]}, "object.radius_range",
     "expected [smallest, largest]"),
    ({"model": "cylinder_radius", "radius_range": [0.01, 0.08]}, "object.radius_range[0]",
     "it looks like metres"),
    ({"model": "cylinder_radius", "radius": 90}, "object.radius", "within radius_range"),
    ({"model": "cylinder_radius", "radius_sigma": 0}, "object.radius_sigma", "> 0.0"),
    ({"model": "plane", "theta_max_deg": 90}, "object.theta_max_deg", "<= 85.0"),
    ({"model": "plane", "shape": "cylinder"}, "object.shape", "contradicts model 'plane'"),
    ({"model": "plane", "corner_angle_deg": 90}, "object.corner_angle_deg",
     "only with model: corner"),
    ({"model": "corner", "corner_angle_deg": 180}, "object.corner_angle_deg", "<= 170.0"),
])
def test_config_object_errors(obj: dict, key: str, words: str) -> None:
    from psn_daemon.config.loader import loads_config
    from psn_daemon.errors import ConfigError

    with pytest.raises(ConfigError) as e:
        loads_config(_with_object(obj))
    assert key in str(e.value) and words in str(e.value), str(e.value)
