"""The ``board:`` config section: defaults, values, and errors that name the file and key."""

from __future__ import annotations

from pathlib import Path

import pytest
from test_daemon_fakes import PSN4

from psn_daemon.config import load_config
from psn_daemon.config.board import BoardConfig, board_config
from psn_daemon.errors import ConfigError

BASE = PSN4.read_text()


def with_board(tmp_path: Path, board_yaml: str) -> Path:
    p = tmp_path / "psn.yaml"
    p.write_text(BASE + "\nboard:\n" + board_yaml)
    return p


def test_absent_section_gives_defaults() -> None:
    b = board_config(load_config(PSN4))
    assert b == BoardConfig(source=str(PSN4))
    assert b.reconnect_initial_s == 0.2 and b.reconnect_max_s == 5.0 and b.stale_periods == 50


def test_all_keys(tmp_path: Path) -> None:
    p = with_board(tmp_path, """\
  port: /dev/ttyACM3
  baudrate: 115200
  rate_hz: 500
  gain_mode: fixed
  gain_idx: 2
  gains: [0.5, 2, 8, 32]
  channels: {s1: 3, s2: 2, s3: 1, s4: 0}
  handshake_timeout_s: 1.5
  reconnect_initial_s: 0.1
  reconnect_max_s: 2
  stale_periods: 20
""")
    b = board_config(load_config(p))
    assert b.port == "/dev/ttyACM3" and b.baudrate == 115200 and b.rate_hz == 500.0
    assert b.gain_mode == "fixed" and b.gain_idx == 2 and b.gains == (0.5, 2.0, 8.0, 32.0)
    assert b.channels == (("s1", 3), ("s2", 2), ("s3", 1), ("s4", 0))
    assert (b.handshake_timeout_s, b.reconnect_initial_s, b.reconnect_max_s) == (1.5, 0.1, 2.0)
    assert b.stale_periods == 20 and b.source == str(p)


@pytest.mark.parametrize(("yaml_text", "message"), [
    ("  baud: 9600\n", r"board\.baud: unknown key 'baud'; did you mean 'baudrate'"),
    ("  rate: 1000\n", r"board\.rate: unknown key.*rate_hz"),
    ("  gain_idx: 1\n", r"board\.gain_idx: gain_idx applies only with gain_mode: fixed"),
    ("  gain_mode: manual\n", r"board\.gain_mode: expected one of auto, fixed"),
    ("  channels: {s1: 0, s2: 0}\n", r"board\.channels\.s2: channel 0 is already assigned"),
    ("  channels: [0, 1]\n", r"board\.channels: expected a mapping"),
    ("  reconnect_initial_s: 3\n  reconnect_max_s: 1\n", r"board\.reconnect_max_s: expected"),
    ("  handshake_timeout_s: 0\n", r"board\.handshake_timeout_s: expected a value > 0"),
    ("  gains: []\n", r"board\.gains: expected at least one gain"),
])
def test_errors_name_file_and_key(tmp_path: Path, yaml_text: str, message: str) -> None:
    p = with_board(tmp_path, yaml_text)
    with pytest.raises(ConfigError, match=message) as ei:
        load_config(p)
    assert str(p) in str(ei.value)
