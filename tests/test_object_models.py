"""The object models of psn_daemon.model: one h(x) per model, its forms agreeing, its Jacobian.

- The scalar per-sensor forms (Python floats, the fast filter's loop) equal the vectorised
  forms (numpy) at the same inputs, value by value, in and out of the domain.
- Each model's analytic H matches central differences of its h over its domain (hypothesis).
- Nothing non-finite ever comes out, whatever the state; out-of-model rows are zero.
- The config's ``object:`` section builds each model, and its errors name the key.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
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


CHECKED: list[int] = []


@given(model_points())
@settings(max_examples=300, deadline=None)
def test_model_jacobians_match_central_differences(pt: tuple) -> None:
    """Each model's analytic H against central differences of its own h, at every sensor in
    its domain (and not straddling its edge); never any velocity column."""
    model, arr, x = pt
    meas = model.measure(x, arr)
    assert meas.H.shape == (arr.m, model.n_state)
    n_checked = 0
    for j in range(model.n_state):
        # lambda and the corner's orientation (rad: 1e-6 moves a face by 0.1 µm at 100 mm) take
        # smaller steps than the lengths (mm), so that truncation stays below the tolerance
        step = 1e-6 if model.state_names[j] in ("lambda", "psi") else 1e-4
        xp, xm = x.copy(), x.copy()
        xp[j] += step
        xm[j] -= step
        mp, mm = model.measure(xp, arr), model.measure(xm, arr)
        ok = meas.valid & mp.valid & mm.valid
        fd = (mp.h - mm.h) / (2 * step)
        H = meas.H[:, j]
        tol = 1e-5 * (np.abs(meas.h) / max(1.0, abs(x[j])) + np.abs(H)) + 1e-6 * np.abs(meas.h)
        assert (np.abs(fd - H)[ok] <= tol[ok] + 1e-12).all(), (model, j, fd, H)
        n_checked += int(ok.sum())
    CHECKED.append(n_checked)
    assert (meas.H[:, 1] == 0.0).all() and (meas.H[:, 3] == 0.0).all()
    assert set(np.flatnonzero(np.abs(meas.H).sum(axis=0))) <= set(model.h_cols)


def test_jacobian_checks_were_made() -> None:
    """The points above do lie in the domains: most examples checked several sensors."""
    CHECKED.clear()
    test_model_jacobians_match_central_differences()
    assert np.median(CHECKED) >= 10, CHECKED[:20]


@given(model_points())
@settings(max_examples=300, deadline=None)
def test_scalar_rows_equal_vector_measure(pt: tuple) -> None:
    """Each model's scalar form (the fast filter's) gives its vectorised h and H and domain."""
    model, arr, x = pt
    meas = model.measure(x, arr)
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
    ({"model": "cylinder_radius", "theta_max_deg": 60}, "object.theta_max_deg",
     "only with model: plane"),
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
