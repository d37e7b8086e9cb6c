"""The filters with the object models: the plane and the estimated radius.

- The fast filter (scalar and numpy paths) computes the reference Ekf's step for each model,
  compared one step at a time from the same prior (as tests/test_ekf_fast.py does for the
  paper's cylinder), over runs with missing samples, sensors out of model and gating.
- The default model is the config's cylinder: a filter given it explicitly is the same filter
  bit for bit.
- On data from the model's own h, the radius filter finds the radius from a start 25 mm off,
  and the plane filter the surface's distance and orientation.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from psn_daemon.estimation.ekf import Ekf, StepOut
from psn_daemon.estimation.fast_ekf import FastEkf
from psn_daemon.model.layouts import fan_config
from psn_daemon.model.measurement import SensorArray
from psn_daemon.model.objects import Corner, Cylinder, CylinderRadius, ObjectModel, Plane

TOL = 1e-9


def _truth(model: ObjectModel, n: int, rng: np.random.Generator) -> np.ndarray:
    """True states at 1 kHz: a slow sway in front of the fan (and a radius of 20 mm)."""
    t = np.arange(n) * 1e-3
    x = np.zeros((n, model.n_state))
    w = 2 * math.pi * 0.5
    x[:, 0] = 4.0 * np.sin(0.3 * w * t)
    x[:, 1] = 4.0 * 0.3 * w * np.cos(0.3 * w * t)
    x[:, 2] = 75.0 + 6.0 * np.sin(w * t)
    x[:, 3] = 6.0 * w * np.cos(w * t)
    x[:, 4] = 0.9
    if isinstance(model, CylinderRadius):
        x[:, 5] = 20.0
    elif isinstance(model, Corner):
        x[:, 5] = math.pi / 2 + 0.15                    # a box edge turned by 8.6°
    return x


def _signals(model: ObjectModel, arr: SensorArray, x: np.ndarray,
             rng: np.random.Generator) -> np.ndarray:
    y = np.array([model.measure(xk, arr).h for xk in x])
    return y + rng.standard_normal(y.shape)


def _run(model: ObjectModel, m: int, n: int, seed: int, gate: float | None,
         iterations: int = 1):
    over: dict[str, object] = {"x0": [0.0, 0.0, 80.0, 0.0, 1.0]}
    if iterations > 1:
        over["update"] = {"iterations": iterations, "tol_mm": 1e-3, "iterate_above_mm": 0.5}
    if gate is not None:
        over["gate_mahalanobis2"] = gate
    cfg = fan_config(m, seed=seed, filter_overrides=over)
    arr = SensorArray.from_config(cfg)
    rng = np.random.default_rng(seed)
    x = _truth(model, n, rng)
    y = _signals(model, arr, x, rng)
    y[rng.random(y.shape) < 0.1] = np.nan
    if gate is not None:
        y[rng.random(y.shape) < 0.01] *= 30.0
    t = np.arange(n) * 1e-3 + rng.uniform(0.0, 3e-4, n)
    return cfg, t, y, x


MODELS = {"plane": Plane(), "radius": CylinderRadius(), "corner": Corner()}


@pytest.mark.parametrize(("name", "m", "mode", "gate", "iterations"), [
    ("plane", 4, "scalar", None, 1), ("plane", 5, "scalar", 9.0, 1),
    ("plane", 5, "vector", 9.0, 1), ("plane", 4, "scalar", None, 5),
    ("radius", 4, "scalar", None, 1), ("radius", 5, "scalar", 9.0, 1),
    ("radius", 5, "vector", 9.0, 1), ("radius", 4, "scalar", None, 5),
    ("radius", 4, "vector", None, 5),
    ("corner", 5, "scalar", 9.0, 1), ("corner", 5, "vector", 9.0, 1),
    ("corner", 4, "scalar", None, 5),
])
def test_fast_matches_reference_step_by_step(name: str, m: int, mode: str,
                                             gate: float | None, iterations: int) -> None:
    model = MODELS[name]
    cfg, t, y, _ = _run(model, m, 600, seed=m, gate=gate, iterations=iterations)
    ref = Ekf(cfg, model=model)
    fast = FastEkf(cfg, mode=mode, model=model)  # type: ignore[arg-type]
    n = model.n_state
    assert fast.mode == mode and ref.x.shape == (n,) and fast.x.shape == (n,)
    used = gated = iterated = 0
    for k in range(len(t)):
        if k:
            fast.reset(x0=ref.x, P0=ref.P)
            fast.t = ref.t
        a = ref.step(float(t[k]), y[k])
        b = fast.step(float(t[k]), y[k])
        for mask in ("used", "missing", "out_of_model", "gated"):
            assert np.array_equal(getattr(a, mask), getattr(b, mask)), (k, mask)
        sig = np.sqrt(np.diag(a.P_prior))
        assert (np.abs(b.x - a.x) <= TOL * (np.abs(a.x) + sig)).all(), (k, b.x - a.x)
        assert (np.abs(b.P - a.P) <= TOL * np.outer(sig, sig)).all(), k
        assert (np.isnan(a.nis) and np.isnan(b.nis)) or \
            abs(b.nis - a.nis) <= TOL * (abs(a.nis) + a.n_used), k
        np.testing.assert_allclose(b.h_pred, a.h_pred, rtol=1e-12, atol=1e-12)
        assert a.iterations == b.iterations, k
        used += a.n_used
        gated += int(a.gated.sum())
        iterated += a.iterations > 1
    assert used > 2 * len(t) and (gate is None or gated > 0)
    assert (iterations > 1) == (iterated > 0)
    assert fast.n_out_of_model == ref.n_out_of_model and fast.n_gated == ref.n_gated


def test_explicit_cylinder_is_the_default_bit_for_bit() -> None:
    cfg, t, y, _ = _run(Cylinder(32.75), 4, 400, seed=1, gate=9.0)
    a, b = FastEkf(cfg), FastEkf(cfg, model=Cylinder(cfg.object.radius))
    ra, rb = Ekf(cfg), Ekf(cfg, model=Cylinder(cfg.object.radius))
    oa, ob = StepOut(4), StepOut(4)
    for k in range(len(t)):
        a.step_into(float(t[k]), y[k], oa)
        b.step_into(float(t[k]), y[k], ob)
        assert np.array_equal(oa.x, ob.x) and np.array_equal(oa.P, ob.P)
        sa, sb = ra.step(float(t[k]), y[k]), rb.step(float(t[k]), y[k])
        assert np.array_equal(sa.x, sb.x) and np.array_equal(sa.P, sb.P)


def test_radius_filter_finds_the_radius() -> None:
    """From 45 mm (the middle of 10-80) to the true 20 mm, within 1 mm after 1.5 s, with its
    sigma honest; the state stays 6 long through step_into and step_row."""
    model = CylinderRadius()
    cfg, t, y, x = _run(model, 4, 2000, seed=7, gate=None)
    f = FastEkf(cfg, model=model)
    out = StepOut(4, n_state=6)
    for k in range(len(t)):
        f.step_into(float(t[k]), y[k], out)
    assert abs(out.x[5] - 20.0) < 1.0, out.x
    assert abs(out.x[5] - 20.0) < 4.0 * math.sqrt(out.P[5, 5])
    assert math.hypot(out.x[0] - x[-1, 0], out.x[2] - x[-1, 2]) < 1.0
    row = f.step_row(float(t[-1]) + 1e-3, y[-1])
    assert len(row) == 6 + 6 + 2


def test_radius_state_kept_in_its_range() -> None:
    """A radius the data push beyond the range stops at its edge (both paths, reference)."""
    model = CylinderRadius(radius_range=(30.0, 40.0), radius0=35.0)
    cfg, t, y, _ = _run(CylinderRadius(), 4, 800, seed=3, gate=None)    # true r = 20 mm
    for f in (FastEkf(cfg, model=model), FastEkf(cfg, mode="vector", model=model),
              Ekf(cfg, model=model)):
        lo = math.inf
        for k in range(len(t)):
            f.step(float(t[k]), y[k])
            lo = min(lo, float(f.x[5]))
        assert lo == 30.0 and 30.0 <= f.x[5] <= 40.0


def test_plane_filter_finds_the_surface() -> None:
    """A still surface 40 mm from G, its normal 75° from G's x-axis (tilted 15° across the
    palm), seen by 6 sensors over 90 mm with lines of sight fanned by up to 40°: from a start
    facing the palm at 80 mm, its distance and orientation within 3 sigma and within 0.5 mm
    and 1° after 2 s. (With nearly parallel lines of sight a plane's distance trades against
    lambda, so the layout is fanned wide; the observability analysis maps where it holds.)"""
    model = Plane()
    cfg = fan_config(6, width_mm=90.0, tilt_deg=40.0, seed=5,
                     filter_overrides={"x0": [0.0, 0.0, 80.0, 0.0, 1.0]})
    arr = SensorArray.from_config(cfg)
    rng = np.random.default_rng(5)
    rho, phi = 40.0, math.radians(75.0)
    x_true = np.array([rho * math.cos(phi), 0.0, rho * math.sin(phi), 0.0, 0.9])
    assert model.measure(x_true, arr).valid.all()
    n = 2000
    y = _signals(model, arr, np.tile(x_true, (n, 1)), rng)
    f = FastEkf(cfg, model=model)
    for k in range(n):
        f.step(k * 1e-3, y[k])
    est = model.shape(f.x)
    # sigma of rho and phi from P's position block (rho along n, phi across it)
    P = f.P[np.ix_((0, 2), (0, 2))]
    nrm = np.array([math.cos(phi), math.sin(phi)])
    tan = np.array([-math.sin(phi), math.cos(phi)])
    s_rho, s_phi = math.sqrt(nrm @ P @ nrm), math.sqrt(tan @ P @ tan) / rho
    assert abs(est["rho"] - rho) < min(0.5, 3 * s_rho), (est, s_rho)
    assert abs(est["phi"] - phi) < min(math.radians(1.0), 3 * s_phi), (est, s_phi)


@pytest.mark.parametrize("name", ["plane", "radius", "corner"])
@pytest.mark.parametrize("mode", ["scalar", "vector"])
def test_garbage_gaps_and_leaving_never_poison_the_state(name: str, mode: str) -> None:
    """Garbage signals (1e300, ±inf, NaN, negative), gaps beyond max_gap_s and an object that
    leaves the field: x and P stay finite with a positive diagonal, the counters add up."""
    model = MODELS[name]
    cfg, t, y, _ = _run(model, 4, 900, seed=11, gate=None)
    rng = np.random.default_rng(11)
    y = y.copy()
    for v in (1e300, math.inf, -math.inf, math.nan, -50.0):
        y[rng.random(y.shape) < 0.02] = v
    y[300:400] = rng.standard_normal((100, 4))           # the object gone: noise only
    t = t.copy()
    t[500:] += 1.0                                       # a gap: re-initialise
    f = FastEkf(cfg, mode=mode, model=model)  # type: ignore[arg-type]
    ref = Ekf(cfg, model=model)
    for k in range(len(t)):
        for g in (f, ref):
            g.step(float(t[k]), y[k])
            assert np.isfinite(g.x).all() and np.isfinite(g.P).all()
            assert (np.diag(g.P) > 0).all()
    assert f.n_resets == ref.n_resets == 1 and f.n_steps == len(t)


def test_corner_filter_finds_the_edge() -> None:
    """A still box edge 50 mm from the palm, turned by -8.6°, seen by 4 sensors: from a start
    3 mm off, its position within 0.5 mm and its orientation within 1° (and 3 sigma) after
    2 s. (The corner has four static unknowns, so it needs four sensors on its faces.)"""
    model = Corner()
    cfg = fan_config(4, seed=5, filter_overrides={"x0": [3.0, 0.0, 47.0, 0.0, 1.0]})
    arr = SensorArray.from_config(cfg)
    rng = np.random.default_rng(5)
    x_true = np.array([0.0, 0.0, 50.0, 0.0, 0.9, math.pi / 2 - 0.15])
    assert model.measure(x_true, arr).valid.all()
    n = 2000
    y = _signals(model, arr, np.tile(x_true, (n, 1)), rng)
    f = FastEkf(cfg, model=model)
    for k in range(n):
        f.step(k * 1e-3, y[k])
    sig = np.sqrt(np.diag(f.P))
    for j, bound in ((0, 0.5), (2, 0.5), (5, math.radians(1.0))):
        assert abs(f.x[j] - x_true[j]) < min(bound, 3 * sig[j]), (j, f.x, sig)
