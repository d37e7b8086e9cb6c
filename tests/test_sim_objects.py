"""The simulated world's object shapes: ray-cast geometry, the scenario's ``object:`` section,
the shipped object scenarios and the simulated board carrying the shape."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from test_sim_board import Host, _stream

import firmware_protocol as fp
from psn_daemon.config import load_config
from psn_daemon.errors import ConfigError
from psn_daemon.model.geometry import sensor_frame, theta_d
from psn_daemon.sim import World, load_scenario, loads_scenario
from psn_daemon.sim.board import SimBoard
from psn_daemon.sim.electronics import ElectronicsConfig, ambient_residual_mv, counts_to_mv
from psn_daemon.sim.objects import Cylinder, Edge, Plane, Rays, SphereSpecular, TwoCylinders
from psn_daemon.sim.trajectories import Polar

ROOT = Path(__file__).resolve().parent.parent
SCEN = ROOT / "config" / "scenarios"
CFG = load_config(ROOT / "config" / "psn4.yaml")
OBJECT_SCENARIOS = {
    "object_cylinder_r15": Cylinder(15.0), "object_cylinder_r25": Cylinder(25.0),
    "object_cylinder_r32_75": Cylinder(32.75), "object_cylinder_r50": Cylinder(50.0),
    "object_cylinder_r70": Cylinder(70.0), "object_plane": Plane(), "object_plane_tilted": Plane(),
    "object_edge": Edge(90.0, 105.0, 80.0),
    "object_unknown_sphere": SphereSpecular(30.0, 10.0, 0.1),
    "object_unknown_two_cylinders": TwoCylinders((18.0, 18.0), 40.0, 0.0),
}


def _text(obj: str, traj: str = "{kind: stationary, q1: 0.0, q2: 70.0}", truth: str = "") -> str:
    return (f"spec: psn-scenario/1\nname: t\nduration_s: 2\ntrajectory: {traj}\n"
            + (f"object: {obj}\n" if obj else "") + (f"truth: {truth}\n" if truth else ""))


def _world(obj: str, traj: str = "{kind: stationary, q1: 0.0, q2: 70.0}", truth: str = "") -> World:
    return World(loads_scenario(_text(obj, traj, truth), source="t.yaml", base_dir=SCEN), CFG)


def _rays(sx, sy, alpha_deg) -> Rays:
    a = np.radians(np.atleast_1d(np.asarray(alpha_deg, dtype=float)))
    return Rays(np.atleast_1d(np.asarray(sx, float)), np.atleast_1d(np.asarray(sy, float)),
                np.cos(a), np.sin(a))


def _psn4_rays() -> Rays:
    s = World(load_scenario(SCEN / "object_plane.yaml"), CFG).sensors
    return Rays(s.sx, s.sy, s.cos_a, s.sin_a)


# -- geometry ---------------------------------------------------------------------------------


@pytest.mark.parametrize("i", range(4))
@pytest.mark.parametrize("dist", [12.0, 57.0, 140.0])
def test_plane_facing_a_sensor_is_at_its_distance_head_on(i: int, dist: float) -> None:
    """A plane normal to sensor i's line of sight, ``dist`` along it, gives d = dist, theta = 0
    there; the other sensors meet it where their line crosses it (solved as two lines)."""
    rays = _psn4_rays()
    a = np.array([rays.cx[i], rays.cy[i]])
    s = np.array([rays.sx[i], rays.sy[i]])
    p = (a @ (s + dist * a)) * a                 # the plane's nearest point to G's origin
    d, theta = Plane().cast(p[0], p[1], rays)
    assert d[i] == pytest.approx(dist, abs=1e-9) and theta[i] == pytest.approx(0.0, abs=1e-6)
    for k in range(4):
        ak = np.array([rays.cx[k], rays.cy[k]])
        sk = np.array([rays.sx[k], rays.sy[k]])
        # s_k + t a_k lies on the plane: a . (s_k + t a_k) = a . p
        t = (a @ p - a @ sk) / (a @ ak)
        if a @ sk >= a @ p:                       # this face is at or past the plate: contact
            assert d[k] == 0.0
            continue
        assert d[k] == pytest.approx(t, rel=1e-12)
        assert theta[k] == pytest.approx(math.acos(min(1.0, a @ ak)), abs=1e-6)


def test_plane_touching_or_behind_a_sensor_and_at_the_origin_is_contact() -> None:
    rays = _psn4_rays()
    d, _ = Plane().cast(0.0, 0.0, rays)
    np.testing.assert_array_equal(d, 0.0)
    d, _ = Plane().cast(-20.0, 0.0, rays)        # a plate left of the palm, normal along -x
    assert np.all(d[:1] == 0.0) and np.all(d[1:] > 0.0) | np.isinf(d[1:]).all()
    w = _world("{kind: plane}", "{kind: stationary, q1: 0.0, q2: 0.0}")
    np.testing.assert_array_equal(w.response(0.0), 0.0)


def test_cylinder_ray_cast_is_eq2() -> None:
    """Where the line of sight meets the circle, the intersection's distance and angle are
    eq. (2)'s (the filter's own geometry, reached here independently)."""
    rays = _psn4_rays()
    rng = np.random.default_rng(5)
    for r in (10.0, 32.75, 80.0):
        q = rng.uniform([-20, 40], [20, 150], size=(200, 2))
        d, theta = Cylinder(r).cast(q[:, :1], q[:, 1:], rays)
        u, w = sensor_frame(q[:, :1], q[:, 1:], rays.sx, rays.sy, rays.cx, rays.cy)
        hit = np.abs(u) < r
        th2, d2 = theta_d(np.where(hit, u, 0.0), w, r)
        front = hit & (d2 > 0.0)
        assert front.sum() > 100
        np.testing.assert_allclose(d[front], d2[front], rtol=1e-12)
        np.testing.assert_allclose(theta[hit], th2[hit], atol=1e-12)
        assert np.all(d[hit & (d2 <= 0.0)] == 0.0)    # the face inside the circle: contact
        assert np.isinf(d[~hit]).all()


def test_huge_cylinder_approaches_the_plane() -> None:
    rays = _psn4_rays()
    for tilt in (0.0, 12.0):
        n = np.array([math.sin(math.radians(tilt)), math.cos(math.radians(tilt))])
        p = 60.0 * n
        dp, tp = Plane().cast(p[0], p[1], rays)
        for r, tol in ((1e4, 0.05), (1e6, 5e-4)):
            c = p + r * n
            dc, tc = Cylinder(r).cast(c[0], c[1], rays)
            np.testing.assert_allclose(dc, dp, atol=tol)
            np.testing.assert_allclose(np.abs(tc), tp, atol=tol / 10)


def test_two_cylinders_each_sensor_sees_the_nearer() -> None:
    rays = _psn4_rays()
    two = TwoCylinders((15.0, 25.0), 45.0, 20.0)
    rng = np.random.default_rng(11)
    q = rng.uniform([-30, 40], [30, 130], size=(300, 2))
    d, theta = two.cast(q[:, :1], q[:, 1:], rays)
    (ax, ay), (bx, by) = two.centres(q[:, :1], q[:, 1:])
    da, ta = Cylinder(15.0).cast(ax, ay, rays)
    db, tb = Cylinder(25.0).cast(bx, by, rays)
    np.testing.assert_array_equal(d, np.minimum(da, db))
    np.testing.assert_array_equal(theta, np.where(db < da, tb, ta))
    # both seen, and by some sensor each (the case the shipped scenario is about)
    assert np.any(np.isfinite(da) & (da < db)) and np.any(np.isfinite(db) & (db < da))
    # the separation is along axis_deg about the midpoint
    (a0, a1), (b0, b1) = TwoCylinders(separation=40.0, axis_deg=90.0).centres(1.0, 70.0)
    assert (float(a0), float(a1), float(b0), float(b1)) == pytest.approx((1.0, 50.0, 1.0, 90.0))


def test_edge_faces_head_on_and_off_their_ends() -> None:
    edge = Edge(opening_deg=90.0, bisector_deg=90.0, face_length=80.0)
    v = np.array([0.0, 60.0])
    for (ex, ey, nx, ny) in edge.faces():
        assert ex * nx + ey * ny == pytest.approx(0.0, abs=1e-12)
        assert ny < 0.0                           # both faces face the palm
        for s_along, dist in ((20.0, 50.0), (79.0, 10.0)):
            hit = v + s_along * np.array([ex, ey])
            src = hit + dist * np.array([nx, ny])
            alpha = math.degrees(math.atan2(-ny, -nx))
            d, theta = edge.cast(v[0], v[1], _rays(src[0], src[1], alpha))
            assert d[0] == pytest.approx(dist, rel=1e-9) and theta[0] == pytest.approx(0.0, abs=1e-6)
        beyond = v + 81.0 * np.array([ex, ey]) + 30.0 * np.array([nx, ny])
        d, _ = edge.cast(v[0], v[1], _rays(beyond[0], beyond[1], math.degrees(math.atan2(-ny, -nx))))
        assert np.isinf(d[0])                     # past the face's end: nothing there
    # straight at the vertex of a 90 deg corner: 45 deg incidence on either face
    d, theta = edge.cast(0.0, 60.0, _rays(0.0, 0.0, 90.0))
    assert d[0] == pytest.approx(60.0) and theta[0] == pytest.approx(math.radians(45.0))
    # a sensor beside the box, looking along it, sees nothing
    d, _ = Edge(bisector_deg=0.0).cast(10.0, 60.0, _rays(0.0, 0.0, 90.0))
    assert np.isinf(d[0])


def test_sphere_specular_is_bright_head_on_and_dark_off_axis() -> None:
    """Its angle law replaces eq. (1)'s: equal to a diffuse cylinder of its radius head-on,
    far below it once the beam meets the surface obliquely."""
    for truth in ("{kind: eq1}", ""):
        sph = _world("{kind: sphere_specular, radius: 30, lobe_deg: 10, diffuse_fraction: 0.1}",
                     truth=truth)
        cyl = _world("{kind: cylinder, radius: 30}", truth=truth)
        sph_d, sph_t = sph.shape.cast(0.0, 70.0, sph.rays)
        np.testing.assert_array_equal(sph_d, cyl.shape.cast(0.0, 70.0, cyl.rays)[0])
        ratio = sph.response(0.0) / cyl.response(0.0)
        for k in range(4):
            deg = math.degrees(abs(sph_t[k]))
            lobe = 0.9 * math.exp(-0.5 * (deg / 10.0) ** 2) + 0.1 * math.cos(sph_t[k])
            diffuse = (math.cos(CFG.sensors[k].beta[2] * sph_t[k]) if truth
                       else max(math.cos(CFG.sensors[k].beta[2] * sph_t[k]), 0.0) ** 1.1)
            assert ratio[k] == pytest.approx(lobe / diffuse, rel=1e-9)
        assert np.abs(np.degrees(sph_t)).max() > 20.0 and ratio.min() < 0.25


def test_default_object_is_the_configs_cylinder_bit_for_bit() -> None:
    t = np.linspace(0, 2, 50)[:, None]
    base = _world("", "{kind: sinusoid, start: [0, 120], end: [0, 60], amplitude: 8, frequency_hz: 1}")
    same = _world(f"{{kind: cylinder, radius: {CFG.object.radius}}}",
                  "{kind: sinusoid, start: [0, 120], end: [0, 60], amplitude: 8, frequency_hz: 1}")
    bare = _world("{kind: cylinder}",
                  "{kind: sinusoid, start: [0, 120], end: [0, 60], amplitude: 8, frequency_hz: 1}")
    assert base.scenario.object is None and bare.scenario.object is None
    assert base.shape == Cylinder(CFG.object.radius)
    np.testing.assert_array_equal(base.response(t), same.response(t))
    np.testing.assert_array_equal(base.response(t), bare.response(t))
    st = base.object_state(np.broadcast_to(t, (50, 4)))
    s = base.sensors
    u, w = sensor_frame(st.q1, st.q2, s.sx, s.sy, s.cos_a, s.sin_a)
    np.testing.assert_array_equal(base.response(t), base.truth.response_uw(u, w, st.lam))


def test_scenario_radius_changes_the_truth_and_the_sensor_frame_helpers() -> None:
    w20 = _world("{kind: cylinder, radius: 20}")
    w33 = _world("")
    assert w20.truth.radius == 20.0
    assert not np.allclose(w20.response(0.0), w33.response(0.0))
    assert w20.sensor_response("s1", 19.0, 80.0) > 0.0 and w33.sensor_response("s1", 21.0, 80.0) > 0.0
    assert w20.sensor_response("s1", 21.0, 80.0) == 0.0
    with pytest.raises(ValueError, match="object is a plane"):
        _world("{kind: plane}").sensor_response("s1", 0.0, 80.0)


# -- scenarios --------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(OBJECT_SCENARIOS))
def test_shipped_object_scenarios(name: str) -> None:
    """Each loads with its shape, is a 2-4 s approach and hold within 100 mm of the palm, and
    every sensor sees the object (well above the 1 mV noise) while it holds."""
    path = SCEN / f"{name}.yaml"
    assert path.read_text().startswith("# ")          # a header saying what it is for
    sc = load_scenario(path)
    assert sc.name == name and 2.0 <= sc.duration_s <= 4.0
    assert sc.object == OBJECT_SCENARIOS[name]
    w = World(sc)
    t_hold = np.linspace(sc.duration_s - 0.5, sc.duration_s, 6)
    st = w.object_state(t_hold)
    np.testing.assert_allclose(st.q1_dot, 0.0, atol=1e-9)
    np.testing.assert_allclose(st.q2_dot, 0.0, atol=1e-9)
    d, _ = w.shape.cast(st.q1[:, None], st.q2[:, None], w.rays)
    assert np.nanmin(np.where(np.isfinite(d), d, np.nan)) < 100.0
    y = w.response(t_hold[:, None])
    assert y.min() > 5.0, y.min()
    assert w.object_state(0.0).q2 > w.object_state(sc.duration_s).q2    # it approaches


@pytest.mark.parametrize(("obj", "message"), [
    ("{kind: cube}", "object.kind: expected one of cylinder, plane, edge"),
    ("{radius: 20}", "object.kind: missing required key"),
    ("{kind: plane, radius: 20}", "object.radius: unknown key"),
    ("{kind: cylinder, radius: 20mm}", "object.radius: expected a number (in mm)"),
    ("{kind: cylinder, radius: -3}", "object.radius: expected a value > 0.0 (in mm)"),
    ("{kind: edge, opening_deg: 180}", "object.opening_deg: expected a value <= 179.0 (in degrees)"),
    ("{kind: edge, opening: 90}", "object.opening: unknown key"),
    ("{kind: sphere_specular, diffuse_fraction: 2}", "object.diffuse_fraction: expected a value <= 1.0"),
    ("{kind: two_cylinders, radius: 10, radii: [10, 20]}", "object.radii: give either radius"),
    ("{kind: two_cylinders, radii: [10, 20, 30]}", "object.radii: expected a list of 2 radii"),
    ("{kind: two_cylinders, separation: 0}", "object.separation: expected a value > 0.0"),
    ("cylinder", "object: expected a mapping"),
])
def test_object_section_errors_name_the_key(obj: str, message: str) -> None:
    with pytest.raises(ConfigError, match="t.yaml: " + message.replace("(", r"\(").replace(")", r"\)")
                       .replace("[", r"\[").replace("]", r"\]")):
        loads_scenario(_text(obj), source="t.yaml", base_dir=SCEN)


def test_polar_trajectory() -> None:
    sc = load_scenario(SCEN / "object_plane_tilted.yaml")
    assert isinstance(sc.trajectory, Polar)
    t = np.linspace(0.01, 3.99, 500)
    _, v1, _, v2 = sc.trajectory.state(t)
    h = 1e-6
    p1, _, p2, _ = sc.trajectory.state(t + h)
    m1, _, m2, _ = sc.trajectory.state(t - h)
    np.testing.assert_allclose(v1, (p1 - m1) / (2 * h), atol=1e-3)
    np.testing.assert_allclose(v2, (p2 - m2) / (2 * h), atol=1e-3)
    end = sc.trajectory.state(4.0)
    assert math.hypot(end[0], end[2]) == pytest.approx(60.0)
    assert math.degrees(math.atan2(end[0], end[2])) == pytest.approx(25.0)
    with pytest.raises(ConfigError, match=r"t.yaml: trajectory.waypoints\[0\].bearing: unknown key"):
        loads_scenario(_text("{kind: plane}", "{kind: polar, waypoints: [{t: 0, distance: 50, "
                             "bearing: 3}]}"), source="t.yaml", base_dir=SCEN)


# -- the simulated board ----------------------------------------------------------------------


def test_board_streams_the_scenarios_shape() -> None:
    """The board's world is the scenario's: SIM_TRUTH is the plate's nearest point, and the
    counts, converted as the host does, are the plate's signals (not a cylinder's there)."""
    sc = loads_scenario(_text("{kind: plane}", "{kind: polar, waypoints: [{t: 0, distance: 80, "
                              "bearing_deg: 0}, {t: 0.5, distance: 60, bearing_deg: 15}]}")
                        .replace("duration_s: 2", "duration_s: 0.5")
                        + f"config: {ROOT / 'config' / 'psn4.yaml'}\n",
                        source="<test>", base_dir=SCEN)
    with SimBoard(sc, fast=True) as board:
        host = Host(board.port)
        seq = host.send(fp.GetInfo())
        info = host.until(lambda f: isinstance(f.msg, fp.Info)).msg
        host.reply(seq)
        _stream(host, board, 1000)
        host.close()
        world = board.world
    assert isinstance(world.shape, Plane)
    samples, truths = host.samples(), host.of(fp.SimTruth)
    assert len(samples) == len(truths) == 500
    t0 = samples[0].t_us
    ts = np.array([(s.t_us - t0) * 1e-6 for s in samples])
    st = world.object_state(ts + 1e-6)
    np.testing.assert_allclose([x.q1 for x in truths], st.q1, atol=1e-3)
    np.testing.assert_allclose([x.q2 for x in truths], st.q2, atol=1e-3)
    assert truths[-1].q1 == pytest.approx(60.0 * math.sin(math.radians(15.0)), abs=0.05)
    counts = np.array([s.counts for s in samples], dtype=float)
    gains = np.array([s.gain_idx for s in samples])
    y = counts_to_mv(counts, gains, info.full_scale_mv, info.adc_bits, info.gains)
    tt = ts[:, None] + np.array(samples[0].offsets_us) * 1e-6 + 1e-6
    resid = (y - world.response(tt) - ambient_residual_mv(tt, ElectronicsConfig()))[10:]
    assert np.abs(resid.mean(axis=0)).max() < 0.3
    assert resid.std(axis=0).max() < 1.5
    cyl = World(replace(sc, object=None), world.cfg)
    assert np.abs(y[-50:] - cyl.response(tt[-50:])).mean() > 20.0
