"""psn_daemon.experiments.recognition: the figures on synthetic runs, one short real run."""

from __future__ import annotations

import math

import numpy as np
import pytest

from psn_daemon.experiments.recognition import (
    SCENARIO_DIR,
    RecognitionRun,
    bank_config,
    checks_of,
    class_share,
    confusion,
    crb_sigmas,
    position_rmse,
    recognised_run,
    size_error,
    unknown_latency,
)
from psn_daemon.messages import ObjectClass, TrackState
from psn_daemon.model.layouts import fan_config
from psn_daemon.sim.scenario import load_scenario
from psn_daemon.sim.world import World

N = 2001
T = np.arange(N) / 1000.0


def _run(true_class: ObjectClass, cls: np.ndarray, state: np.ndarray, *, err: float = 0.0,
         size: float = 25.0, true_size: float = 25.0) -> RecognitionRun:
    truth = np.zeros((N, 5))
    truth[:, 2] = 60.0
    x = truth.copy()
    x[:, 0] += err
    return RecognitionRun(name="synthetic", layout="psn4", kind="cylinder",
                          true_class=true_class, true_size=true_size, t=T, truth=truth,
                          state=state.astype(np.int8), cls=cls.astype(np.int8),
                          prob=np.ones(N), size=np.full(N, size), size_sigma=np.zeros(N), x=x,
                          crb=(0.1, 0.5))


def test_class_share_counts_from_half_a_second_after_the_first_lock() -> None:
    state = np.where(T >= 0.2, int(TrackState.TRACKING), int(TrackState.ACQUIRING))
    cls = np.where(T >= 0.6, 1, 0)             # recognised 0.4 s after the lock
    r = _run(ObjectClass.CYLINDER, cls, state)
    after = T >= 0.7
    assert class_share(r) == pytest.approx(np.mean(cls[after] == 1))
    assert class_share(r) == 1.0
    cls2 = np.where(T >= 0.8, 1, 0)           # 0.1 s late: 100 of 1301 steps wrong
    assert class_share(_run(ObjectClass.CYLINDER, cls2, state)) == pytest.approx(1201 / 1301)
    assert confusion([_run(ObjectClass.CYLINDER, cls2, state)])[("psn4", "CYLINDER")][:2] == \
        [100, 1201]


def test_position_size_and_unknown_figures() -> None:
    state = np.full(N, int(TrackState.TRACKING))
    r = _run(ObjectClass.CYLINDER, np.ones(N), state, err=0.5, size=26.5)
    assert position_rmse(r) == pytest.approx(0.5) and size_error(r) == pytest.approx(1.5)
    c = {ch.check.split(",")[0]: ch for ch in checks_of(r)}
    assert c["position RMSE once recognised"].passed and c["radius error"].passed
    bad = _run(ObjectClass.CYLINDER, np.ones(N), state, size=28.5)
    assert not next(ch for ch in checks_of(bad) if ch.check.startswith("radius")).passed
    # an object outside every model: classed until 0.25 s after it is first seen
    seen = np.where(T >= 0.1, int(TrackState.ACQUIRING), int(TrackState.NO_OBJECT))
    cls = np.where((T >= 0.1) & (T < 0.35), 1, 0)
    u = _run(ObjectClass.UNKNOWN, cls, seen)
    assert unknown_latency(u) == pytest.approx(0.25)
    assert math.isnan(position_rmse(u))
    never = _run(ObjectClass.UNKNOWN, np.zeros(N), seen)
    assert unknown_latency(never) == 0.0 and class_share(never) == 1.0


def test_crlb_shrinks_with_more_sensors_and_is_nan_outside_every_model() -> None:
    truth = np.array([0.0, 0.0, 70.0, 0.0, 0.8])
    c4 = crb_sigmas(fan_config(4), "cylinder", truth, 25.0)
    c8 = crb_sigmas(fan_config(8), "cylinder", truth, 25.0)
    assert 0.0 < c8[0] < c4[0] and 0.0 < c8[1] < c4[1]
    assert all(math.isnan(v) for v in crb_sigmas(fan_config(4), "edge", truth, math.nan))


def test_a_short_real_run_recognises_the_cylinder() -> None:
    world = World(load_scenario(SCENARIO_DIR / "object_cylinder_r32_75.yaml"))
    r = recognised_run(world, bank_config(world.cfg), "psn4", duration_s=1.5)
    assert r.true_class is ObjectClass.CYLINDER and r.true_size == 32.75
    assert class_share(r) > 0.95 and position_rmse(r) < 1.0 and size_error(r) < 2.0


def test_the_gripper_view_draws_the_recognised_shape(tmp_path) -> None:
    import rerun as rr

    from psn_daemon.messages import Estimate, EstimateFlag, Health
    from psn_daemon.model.measurement import SensorArray
    from psn_daemon.viz import geometry
    from psn_daemon.viz.batch import EstimateColumns
    from psn_daemon.viz.writer import RerunWriter

    x = np.array([3.0, 0.0, 60.0, 0.0, 0.8])
    circle = geometry.recognised_outline(int(ObjectClass.CYLINDER), x, 20.0)
    assert np.allclose(np.hypot(circle[:, 0] - 3.0, circle[:, 1] - 60.0), 20.0)
    line = geometry.recognised_outline(int(ObjectClass.PLANE), x, 0.05)
    n = np.array([3.0, 60.0]) / math.hypot(3.0, 60.0)
    assert np.allclose(line @ n, math.hypot(3.0, 60.0))          # every point on the surface
    assert geometry.recognised_outline(int(ObjectClass.UNKNOWN), x, math.nan).shape == (0, 2)
    cfg = fan_config(4)
    rec = rr.RecordingStream("psn-test")
    rec.save(str(tmp_path / "v.rrd"))
    w = RerunWriter(rec, SensorArray.from_config(cfg))
    ests = [Estimate(seq=i, t_board_us=40_000 * i, t_host_ns=0, x=x, P=np.eye(5), nis=1.0,
                     n_used=4, health=Health.OK, flags=EstimateFlag.NONE,
                     track=TrackState.TRACKING, object_class=c, size=s)
            for i, (c, s) in enumerate([(ObjectClass.CYLINDER, 20.0), (ObjectClass.PLANE, 0.05),
                                        (ObjectClass.UNKNOWN, math.nan)])]
    cols = EstimateColumns.from_estimates(ests)
    assert cols.object_class is not None and cols.object_class.tolist() == [1, 2, 0]
    w.write(cols)
    rec.flush()
    del rec
    from psn_daemon.viz import style
    from psn_daemon.viz.rrd_read import read_rrd

    got = read_rrd(tmp_path / "v.rrd")[style.EST_SHAPE]
    strips = next(v for k, v in got.items() if k.endswith("strips"))
    assert [len(s or []) for s in strips] == [1, 1, 0]     # circle, line, nothing when UNKNOWN


def test_the_papers_4_1_and_4_3_hold_with_recognition_on() -> None:
    from psn_daemon.experiments.recognition import paper_rows

    rows = paper_rows(keys=("4.1", "4.3"))
    assert {r[0] for r in rows} == {"4.1", "4.3"} and len(rows) == 7
    assert all(r[6] for r in rows), [r for r in rows if not r[6]]
