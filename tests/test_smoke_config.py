"""The shipped config loads and describes the paper's four-sensor PSN."""

from pathlib import Path

import numpy as np

from psn_daemon.config import load_config
from psn_daemon.model.measurement import SensorArray, measure

ROOT = Path(__file__).resolve().parent.parent


def test_psn4_loads() -> None:
    cfg = load_config(ROOT / "config" / "psn4.yaml")
    assert len(cfg.sensors) == 4
    assert abs(cfg.object.radius - 65.5 / 2) < 1e-12


def test_psn4_sees_the_object_at_its_initial_state() -> None:
    """Every sensor is inside eqs. (1)/(2)'s domain at x0, so the first update uses them all."""
    cfg = load_config(ROOT / "config" / "psn4.yaml")
    meas = measure(np.array(cfg.filter.x0), SensorArray.from_config(cfg))
    assert meas.valid.all() and (meas.h > 0).all()
