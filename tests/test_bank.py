"""psn_daemon.estimation.bank: recognition among object models on simulated data."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from psn_daemon.config.loader import loads_config
from psn_daemon.config.types import PsnConfig
from psn_daemon.estimation.bank import (
    PlaneGrid,
    RadiusGrid,
    RecognitionBank,
    make_supervisor,
    recognise,
    size_of,
)
from psn_daemon.estimation.supervisor import Supervisor
from psn_daemon.messages import ObjectClass, TrackState
from psn_daemon.model.layouts import fan_config
from psn_daemon.model.measurement import SensorArray
from psn_daemon.model.objects import CylinderRadius, Plane
from psn_daemon.sim.scenario import load_scenario
from psn_daemon.sim.world import World

ROOT = Path(__file__).resolve().parent.parent
SCEN = ROOT / "config" / "scenarios"
TRACKING = int(TrackState.TRACKING)


def _bank_cfg(cfg: PsnConfig, candidates: tuple[str, ...] = ("cylinder_radius", "plane")
              ) -> PsnConfig:
    return dataclasses.replace(cfg, object=dataclasses.replace(
        cfg.object, model=candidates[0], radius=45.0, candidates=candidates))


def _run(name: str, cfg: PsnConfig | None = None, duration_s: float | None = None,
         seed: int = 1):
    """A scenario through a fresh bank; per step the state, class, size, published x."""
    world = World(load_scenario(SCEN / f"{name}.yaml"), cfg=cfg)
    bcfg = _bank_cfg(world.cfg)
    rate = bcfg.filter.rate_hz
    dur = world.duration_s if duration_s is None else duration_s
    t = np.arange(round(dur * rate) + 1) / rate
    y = world.sample(t[:, None], np.random.default_rng(seed))
    bank = RecognitionBank(bcfg, use_x0=False)
    state, cls, size, x = [], [], [], []
    for k in range(len(t)):
        state.append(int(bank.step(float(t[k]), y[k])))
        xk, _, rec = recognise(bank)
        cls.append(int(rec.cls))
        size.append(rec.size)
        x.append(xk)
    return (t, world.object_state(t).as_vector(), np.array(state), np.array(cls),
            np.array(size), np.array(x), bank)


def test_a_cylinder_is_recognised_with_its_radius_and_centre() -> None:
    t, truth, state, cls, size, x, _ = _run("object_cylinder_r25", duration_s=1.6)
    late = t >= 1.2                                  # held still at 65 mm from 1.2 s
    assert (state[late] == TRACKING).all() and (cls[late] == ObjectClass.CYLINDER).all()
    assert np.abs(size[late] - 25.0).max() < 2.0
    err = np.hypot(x[late, 0] - truth[late, 0], x[late, 2] - truth[late, 2])
    assert err.max() < 1.0


def test_a_flat_surface_is_recognised_with_its_orientation() -> None:
    t, _, state, cls, size, _, bank = _run("object_plane", duration_s=1.6)
    late = t >= 1.2                                  # held still at 57 mm from 1.2 s
    assert (state[late] == TRACKING).all() and (cls[late] == ObjectClass.PLANE).all()
    assert np.abs(size[late]).max() < math.radians(2.0)      # facing the palm: bearing 0
    assert bank.prob[bank.kinds.index("plane")] > 0.99


def test_an_object_outside_every_model_is_unknown_and_never_tracked() -> None:
    # two cylinders side by side in front of eight sensors: no model fits them
    t, _, state, cls, size, _, _ = _run("object_unknown_two_cylinders",
                                           cfg=fan_config(8, width_mm=80.0, tilt_deg=20.0),
                                           duration_s=1.0)
    after = t >= 0.3
    assert (cls[after] == ObjectClass.UNKNOWN).all() and np.isnan(size[after]).all()
    assert not (state == TRACKING).any()
    assert (state[after] != int(TrackState.NO_OBJECT)).all()     # something is seen


def test_mmae_forgets_and_keeps_the_floor() -> None:
    bank = RecognitionBank(_bank_cfg(fan_config(4)))
    for _ in range(50):                  # model 0 fits (NIS 4 over 4 sensors), 1 does not
        bank._likelihood([4.0, 400.0])
    assert bank.prob[0] == pytest.approx(1.0 - 1e-3, abs=1e-6) and bank.prob[1] >= 1e-3 * 0.99
    n = 0
    while bank.prob[1] < 0.5:            # then the other way round: the floor lets it back
        bank._likelihood([400.0, 4.0])
        n += 1
    assert n < 5
    bank2 = RecognitionBank(_bank_cfg(fan_config(4)))
    for _ in range(3000):                # a small steady lead: bounded by the forgetting
        bank2._likelihood([4.0, 4.02])
    a = bank2._decay
    assert math.log(bank2.prob[0] / bank2.prob[1]) == pytest.approx(0.01 / (1 - a), rel=1e-3)


def test_the_grids_start_near_the_truth() -> None:
    cfg = fan_config(8, width_mm=80.0, tilt_deg=20.0)
    arr = SensorArray.from_config(cfg)
    r = cfg.r_diag()
    cyl = CylinderRadius()
    y = cyl.measure(np.array([4.0, 0.0, 70.0, 0.0, 0.8, 22.0]), arr).h
    h = RadiusGrid(arr).search(y, r, k=1)[0]
    assert math.hypot(h.q1 - 4.0, h.q2 - 70.0) < 8.0 and h.r in (15.0, 25.0)
    b = math.radians(12.0)
    y = Plane().measure(np.array([60.0 * math.sin(b), 0.0, 60.0 * math.cos(b), 0.0, 0.8]),
                        arr).h
    h = PlaneGrid(arr).search(y, r, k=1)[0]
    assert abs(math.hypot(h.q1, h.q2) - 60.0) < 8.0      # two steps: the distance-lambda valley
    assert abs(math.atan2(h.q1, h.q2) - b) < math.radians(6.0)


def test_the_grids_domain_is_the_models() -> None:
    """Each cell of a cylinder grid is in model for a sensor exactly where the model's own
    measure says so (eq. (1)'s angular domain and the estimated-radius model's theta_max
    included), with the same h at lambda = 1; a model-level incidence limit removes cells."""
    arr = SensorArray.from_config(fan_config(8, width_mm=80.0, tilt_deg=20.0))
    for tmax in (90.0, 65.0):
        cyl = CylinderRadius(theta_max_deg=tmax)
        for rad in (15.0, 45.0, 70.0):
            grid = RadiusGrid(arr, radii=(rad,), sin_max=cyl.sin_max).grids[0]
            sel = np.arange(0, grid.q1.size, 37)
            for i in sel.tolist():
                m = cyl.measure(np.array([grid.q1[i], 0.0, grid.q2[i], 0.0, 1.0, rad]), arr)
                assert ((grid.g[i] != 0.0) == m.valid).all(), (tmax, rad, i)
                np.testing.assert_allclose(grid.g[i], m.h, rtol=1e-12, atol=0.0)
    wide = RadiusGrid(arr, radii=(70.0,)).grids[0]
    narrow = RadiusGrid(arr, radii=(70.0,), sin_max=CylinderRadius().sin_max).grids[0]
    assert np.count_nonzero(narrow.g) < np.count_nonzero(wide.g)
    assert ((narrow.g != 0.0) <= (wide.g != 0.0)).all()


def test_a_pinned_model_is_its_own_supervisor_and_reports_its_class() -> None:
    world = World(load_scenario(SCEN / "object_cylinder_r50.yaml"))
    cfg = dataclasses.replace(world.cfg, object=dataclasses.replace(
        world.cfg.object, model="cylinder_radius", radius=45.0))
    sup = make_supervisor(cfg, use_x0=False)
    assert isinstance(sup, Supervisor) and sup.n_state == 6
    t = np.arange(1801) / 1000.0
    y = world.sample(t[:, None], np.random.default_rng(2))
    for k in range(len(t)):
        sup.step(float(t[k]), y[k])
    x, P, rec = recognise(sup)
    assert sup.state is TrackState.TRACKING and x.shape == (5,) and P.shape == (5, 5)
    assert rec.cls is ObjectClass.CYLINDER and rec.probability == 1.0
    assert abs(rec.size - 50.0) < 3.0 and 0.0 < rec.size_sigma < 2.0
    # the paper's cylinder, pinned by its radius: UNKNOWN with no object
    sup0 = make_supervisor(fan_config(4))
    x, _, rec = recognise(sup0)
    assert rec.cls is ObjectClass.UNKNOWN and np.isnan(x).all() and x.shape == (5,)


def test_size_of_a_surface_is_its_bearing_with_first_order_sigma() -> None:
    b = math.radians(20.0)
    x = np.array([50.0 * math.sin(b), 0.0, 50.0 * math.cos(b), 0.0, 1.0])
    P = np.diag([1.0, 0.0, 4.0, 0.0, 0.0])
    size, sig = size_of("plane", x, P)
    assert size == pytest.approx(b)
    # d bearing / d q = (q2, -q1) / rho^2
    assert sig == pytest.approx(math.hypot(x[2] * 1.0, x[0] * 2.0) / 2500.0)


def test_config_candidates() -> None:
    import yaml

    doc = yaml.safe_load((ROOT / "config" / "psn4.yaml").read_text())
    doc["object"] = {}
    obj = loads_config(yaml.safe_dump(doc), base_dir=ROOT / "config").object
    assert obj.candidates == ("cylinder_radius", "plane") and obj.model == "cylinder_radius"
    doc["object"] = {"candidates": ["plane", "cylinder_radius"], "radius_range": [12, 70],
                     "theta_max_deg": 60}
    obj = loads_config(yaml.safe_dump(doc), base_dir=ROOT / "config").object
    assert (obj.model, obj.radius_range, obj.theta_max_deg) == ("plane", (12.0, 70.0), 60.0)
    doc["object"] = {"candidates": ["plane"]}
    obj = loads_config(yaml.safe_dump(doc), base_dir=ROOT / "config").object
    assert obj.candidates == () and obj.model == "plane"        # one candidate: pinned
    doc["object"] = {"radius": 30}
    assert loads_config(yaml.safe_dump(doc), base_dir=ROOT / "config").object.candidates == ()
    from psn_daemon.errors import ConfigError
    for bad, needle in (({"candidates": ["plane", "plane"]}, "listed twice"),
                        ({"candidates": ["plane"], "model": "plane"}, "model pins"),
                        ({"candidates": ["box"]}, "expected one of")):
        doc["object"] = bad
        with pytest.raises(ConfigError, match=needle):
            loads_config(yaml.safe_dump(doc), base_dir=ROOT / "config")


def test_reconfigure_takes_a_new_tuning_and_refuses_new_candidates() -> None:
    from psn_daemon.errors import ConfigError

    cfg = _bank_cfg(fan_config(4))
    bank = RecognitionBank(cfg)
    f2 = dataclasses.replace(cfg.filter, gate_mahalanobis2=25.0)
    bank.reconfigure(dataclasses.replace(cfg, filter=f2))
    assert all(s.cfg.filter.gate_mahalanobis2 == 25.0 for s in bank.sups)
    assert [s.cfg.object.model for s in bank.sups] == ["cylinder_radius", "plane"]
    with pytest.raises(ConfigError, match="candidates changed"):
        bank.reconfigure(_bank_cfg(fan_config(4), ("plane", "cylinder_radius")))
