"""tools/observability.py: the posterior bound and the class distance on the product's object
models, and the tool's outputs (tables, markdown section, pictures)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))

import observability as ob  # noqa: E402

from psn_daemon.model.objects import CylinderRadius, Plane  # noqa: E402

PSN4 = ROOT / "config" / "psn4.yaml"


@pytest.fixture(scope="module")
def lay() -> ob.Layout:
    return ob.Layout.from_config(PSN4)


@pytest.fixture(scope="module")
def models() -> tuple[ob.ObjectModel, ob.ObjectModel]:
    return ob._product_models()


def _fd(f, p: np.ndarray, step: float = 1e-5) -> np.ndarray:
    cols = []
    for k in range(p.size):
        e = np.zeros(p.size)
        e[k] = step * max(1.0, abs(p[k]))
        cols.append((f(p + e) - f(p - e)) / (2 * e[k]))
    return np.stack(cols, axis=1)


def test_models_are_the_products(lay: ob.Layout, models) -> None:
    """h and its static columns are the product's measure at the full state."""
    cyl, plane = models
    p = np.array([3.0, 80.0, 0.7, 28.0])
    m = CylinderRadius().measure(np.array([3.0, 11.0, 80.0, -4.0, 0.7, 28.0]), lay.arr)
    np.testing.assert_array_equal(cyl.h(p, lay), m.h)
    np.testing.assert_array_equal(cyl.jac(p, lay), m.H[:, [0, 2, 4, 5]])
    np.testing.assert_allclose(cyl.jac(p, lay), _fd(lambda x: cyl.h(x, lay), p), rtol=1e-5,
                               atol=1e-6)
    q = np.array([8.0, 60.0, 0.7])
    mp = Plane().measure(np.array([8.0, 0.0, 60.0, 0.0, 0.7]), lay.arr)
    np.testing.assert_array_equal(plane.h(q, lay), mp.h)
    np.testing.assert_allclose(plane.jac(q, lay), _fd(lambda x: plane.h(x, lay), q), rtol=1e-5,
                               atol=1e-6)


def test_posterior_bound_is_the_prior_plus_the_frames_information(lay: ob.Layout, models) -> None:
    cyl, _ = models
    p = np.array([0.0, 85.0, 0.8, 32.75])
    h, H = cyl.h(p, lay), _fd(lambda x: cyl.h(x, lay), p)
    use = ob.trusted(*cyl.geometry(p, lay))
    assert use.all()
    prior = np.diag(1.0 / np.array([*lay.prior_var, ob.RADIUS_PRIOR_SD ** 2]))
    for n, e in ((1.0, 0.0), (500.0, 0.01)):
        w = 1.0 / (lay.r_var / n + (e * h) ** 2)
        want = np.linalg.inv(prior + H.T @ (H * w[:, None]))
        np.testing.assert_allclose(ob.posterior_crb(cyl, p, lay, n, e), want, rtol=1e-4)
    # more frames, no model error: the bound shrinks towards the data's
    sd = [math.sqrt(ob.posterior_crb(cyl, p, lay, n, 0.0)[3, 3]) for n in (1, 100, 10000)]
    assert sd[0] > sd[1] > sd[2]
    # the model error is a floor that averaging does not remove
    floor = math.sqrt(ob.posterior_crb(cyl, p, lay, 1e9, 0.01)[3, 3])
    assert floor > 0.5 * math.sqrt(ob.posterior_crb(cyl, p, lay, 500, 0.01)[3, 3])


def test_grazing_views_carry_no_information(lay: ob.Layout, models) -> None:
    d = np.array([50.0, 50.0, 5.0, np.inf])
    th = np.radians([30.0, 80.0, 0.0, 0.0])
    e = ob.model_error(d, th, 0.01)
    assert e[0] == pytest.approx(0.01, abs=1e-4) and e[1] > 0.99 and e[2] > 0.9
    assert list(ob.trusted(d, th)) == [True, False, False, False]
    cyl, _ = models
    # the tangent of a small cylinder: the product's dh/dq blows up there; the bound stays finite
    p = np.array([0.0, 45.0, 0.8, 15.0])
    C = ob.posterior_crb(cyl, p, lay, 500, 0.01)
    assert np.all(np.isfinite(C)) and np.all(np.diag(C) > 0)


def test_distance_finds_the_model_itself_and_scales_with_the_frames(lay: ob.Layout, models) -> None:
    cyl, plane = models
    y = cyl.h(np.array([0.0, 90.0, 0.8, 40.0]), lay)
    d, th = cyl.geometry(np.array([0.0, 90.0, 0.8, 40.0]), lay)
    e = ob.model_error(d, th, 0.0)
    self_fit, p = ob.min_distance(y, e, cyl, ob.starts(cyl, 50.0), lay, 1.0, 0.0)
    assert self_fit < 1e-3 and p[3] == pytest.approx(40.0, abs=0.05)
    one, _ = ob.min_distance(y, e, plane, ob.starts(plane, 50.0), lay, 1.0, 0.0)
    four, _ = ob.min_distance(y, e, plane, ob.starts(plane, 50.0), lay, 4.0, 0.0)
    assert one > 1.0 and four == pytest.approx(2.0 * one, rel=1e-3)   # sqrt(N) without model error


def test_what_four_sensors_can_tell_apart(lay: ob.Layout, models) -> None:
    """psn4: a cylinder close to the palm is no plate; but four readings fit a cylinder with
    four free parameters (q1, q2, lambda, r) whatever shape made them."""
    cyl, plane = models
    y = cyl.h(np.array([0.0, 55.0, 0.8, 25.0]), lay)
    e = ob.model_error(*cyl.geometry(np.array([0.0, 55.0, 0.8, 25.0]), lay), 0.01)
    assert ob.min_distance(y, e, plane, ob.starts(plane, 30.0), lay, 500, 0.01)[0] > ob.DELTA_95
    y, d, th = ob.shape_signal(ob.SphereSpecular(30.0, 10.0, 0.1), 0.0, 100.0, 0.8, lay)
    assert np.all(y > 5.0)
    e = ob.model_error(d, th, 0.01)
    assert ob.min_distance(y, e, cyl, ob.starts(cyl, 70.0), lay, 500, 0.01)[0] < 1.0


def test_told_apart_intervals() -> None:
    r = np.arange(20.0, 101.0, 10.0)
    assert ob.told_apart(r, np.array([5, 5, 1, np.nan, 4, 4, 4, 0, 9])) == "20-30, 60-80, 100 mm"
    assert ob.told_apart(r, np.zeros(9)) == "never"
    assert math.isclose(ob.DELTA_95, 3.29, abs_tol=0.005)


def test_psn8_is_psn4_with_finger_sensors() -> None:
    from psn_daemon.config import load_config

    c4, c8 = load_config(PSN4), load_config(ROOT / "config" / "psn8.yaml")
    assert len(c8.sensors) == 8
    assert [(s.x, s.y, s.alpha) for s in c8.sensors[:4]] == [(s.x, s.y, s.alpha) for s in c4.sensors]
    # the finger sensors carry the palm heads' calibrations (same design, not yet their own)
    assert {s.beta for s in c8.sensors[4:]} <= {s.beta for s in c8.sensors[:4]}
    for s in c8.sensors[4:]:
        assert abs(s.x) > 40.0 and s.y > 0.0          # on the fingers, beside the palm's row
    # mirror-symmetric about G's y-axis, as psn4
    for a, b in ((4, 5), (6, 7)):
        sa, sb = c8.sensors[a], c8.sensors[b]
        assert sa.x == -sb.x and sa.y == sb.y and math.isclose(sa.alpha + sb.alpha, math.pi)


def test_cli_writes_tables_markdown_and_pictures(tmp_path: Path, capsys, monkeypatch) -> None:
    # a smaller analysis than the docs' (two radii, a cylinder, a plate and the ball), so that
    # the test runs in seconds; what each entry means is tested above
    monkeypatch.setattr(ob, "RADII", (15.0, 32.75))
    monkeypatch.setattr(ob, "TILTS_DEG", (0.0,))
    full = ob.truths
    monkeypatch.setattr(ob, "truths", lambda *a: [t for t in full(*a) if t.label in (
        "cylinder r = 32.75 mm", "plane, tilted 0 deg", "specular ball r = 30 mm")])
    page = tmp_path / "obs.md"
    page.write_text("# Observability\n\nhand-written text stays\n")
    rc = ob.main(["--objects", "--layouts", str(PSN4), "--ranges", "40", "40", "10",
                  "--q2", "40", "60", "--step", "10", "--plot", str(tmp_path / "img"),
                  "--markdown", str(page)])
    assert rc == 0
    out = capsys.readouterr().out
    assert "Radius of a cylinder" in out and "specular ball" in out
    text = page.read_text()
    assert "hand-written text stays" in text
    assert "<!-- BEGIN observability_objects" in text and "Command: `" in text
    assert "| psn4 | r = 32.75 mm |" in text
    for name in ("radius", "radius_map", "plane", "classes"):
        png = tmp_path / "img" / f"observability_{name}.png"
        assert png.read_bytes()[:4] == b"\x89PNG"
        assert f"observability_{name}.png" in text
    with pytest.raises(SystemExit):
        ob.main(["--objects", "--window-s", "0"])
