"""The shipped config loads and describes the paper's four-sensor PSN."""

from pathlib import Path

from psn_daemon.config import load_config

ROOT = Path(__file__).resolve().parent.parent


def test_psn4_loads() -> None:
    cfg = load_config(ROOT / "config" / "psn4.yaml")
    assert len(cfg.sensors) == 4
    assert abs(cfg.object.radius - 65.5 / 2) < 1e-12
