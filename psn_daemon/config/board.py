"""The ``board:`` config section: how the daemon talks to the multiplexing board.

Registered in :data:`psn_daemon.config.loader.SECTION_PARSERS`; absent means all defaults.

.. code-block:: yaml

    board:
      port: /dev/ttyACM0          # optional; `psn-daemon run --port` overrides it
      baudrate: 921600            # bit/s (ignored by USB CDC-ACM and ptys)
      rate_hz: 1000               # sample rate asked of the board; default: filter.rate_hz
      gain_mode: auto             # auto: the board ranges each channel; fixed: gain_idx for all
      gain_idx: 0                 # fixed mode only: index into the board's gains table
      gains: [1, 2, 4, 8]         # optional: the gains table the board must report
      channels: {s1: 0, s2: 1}    # optional: sensor name -> board channel; default sensor i = i
      handshake_timeout_s: 2.0    # total time to wait for INFO / ACK, s
      reconnect_initial_s: 0.2    # first reconnect delay, s (doubles, with jitter)
      reconnect_max_s: 5.0        # reconnect delay cap, s
      stale_periods: 50           # no SAMPLES for this many sample periods = STALE
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal

from psn_daemon.config.validate import Node

log = logging.getLogger(__name__)

_KEYS = ("port", "baudrate", "rate_hz", "gain_mode", "gain_idx", "gains", "channels",
         "handshake_timeout_s", "reconnect_initial_s", "reconnect_max_s", "stale_periods")


@dataclass(frozen=True)
class BoardConfig:
    """The parsed ``board:`` section (see the module docstring for the YAML).

    :param port: serial device or pyserial URL, or None (then ``--port``/``--sim`` must give it).
    :param baudrate: bit/s.
    :param rate_hz: sample rate to request with START, Hz; None means ``filter.rate_hz``.
    :param gain_mode: ``auto`` or ``fixed``.
    :param gain_idx: the gain index sent with SET_GAIN in fixed mode.
    :param gains: the expected gains table (dimensionless), or None to accept the board's.
    :param channels: ``(sensor name, channel)`` pairs, or None for sensor i on channel i.
    :param handshake_timeout_s: total wait for the board's INFO and ACK, s.
    :param reconnect_initial_s: first delay before reopening a lost port, s.
    :param reconnect_max_s: cap of the doubling delay, s.
    :param stale_periods: sample periods without a SAMPLES frame before health is STALE.
    :param source: the config file, for error messages raised after parsing.
    """

    port: str | None = None
    baudrate: int = 921_600
    rate_hz: float | None = None
    gain_mode: Literal["auto", "fixed"] = "auto"
    gain_idx: int = 0
    gains: tuple[float, ...] | None = None
    channels: tuple[tuple[str, int], ...] | None = None
    handshake_timeout_s: float = 2.0
    reconnect_initial_s: float = 0.2
    reconnect_max_s: float = 5.0
    stale_periods: int = 50
    source: str = "<memory>"


def parse_board(node: Node) -> BoardConfig:
    """Parse the ``board:`` section; ``node.value`` may be ``{}`` (all defaults)."""
    if node.value is None:
        return BoardConfig(source=node.file)
    f = node.mapping(optional=_KEYS)
    kw: dict[str, object] = {"source": node.file}
    if (n := f.opt("port")) is not None:
        kw["port"] = n.as_str()
    if (n := f.opt("baudrate")) is not None:
        kw["baudrate"] = n.as_int(lo=300, hi=100_000_000)
    if (n := f.opt("rate_hz")) is not None:
        kw["rate_hz"] = n.as_float(lo=1.0, hi=100_000.0, unit="Hz")
    if (n := f.opt("gain_mode")) is not None:
        kw["gain_mode"] = n.as_str(choices=("auto", "fixed"))
    if (n := f.opt("gain_idx")) is not None:
        if kw.get("gain_mode") != "fixed":
            raise n.error("gain_idx applies only with gain_mode: fixed")
        kw["gain_idx"] = n.as_int(lo=0, hi=255)
    if (n := f.opt("gains")) is not None:
        gains = n.as_floats(lo=0.0, lo_open=True, unit="dimensionless")
        if not gains:
            raise n.error("expected at least one gain")
        kw["gains"] = gains
    if (n := f.opt("channels")) is not None:
        kw["channels"] = _parse_channels(n)
    for key in ("handshake_timeout_s", "reconnect_initial_s", "reconnect_max_s"):
        if (n := f.opt(key)) is not None:
            kw[key] = n.as_float(lo=0.0, lo_open=True, unit="s")
    if (n := f.opt("stale_periods")) is not None:
        kw["stale_periods"] = n.as_int(lo=2)
    cfg = BoardConfig(**kw)  # type: ignore[arg-type]
    if cfg.reconnect_max_s < cfg.reconnect_initial_s:
        raise f.get("reconnect_max_s").error(
            f"expected reconnect_max_s >= reconnect_initial_s ({cfg.reconnect_initial_s} s), "
            f"got {cfg.reconnect_max_s}")
    return cfg


def _parse_channels(node: Node) -> tuple[tuple[str, int], ...]:
    if not isinstance(node.value, dict):
        raise node.error("expected a mapping of sensor name -> board channel number")
    f = node.mapping(optional=tuple(str(k) for k in node.value))
    out: list[tuple[str, int]] = []
    used: dict[int, str] = {}
    for name in node.value:
        ch = f.get(name).as_int(lo=0, hi=255)
        if ch in used:
            raise f.get(name).error(f"channel {ch} is already assigned to sensor {used[ch]!r}")
        used[ch] = name
        out.append((str(name), ch))
    return tuple(out)


def board_config(cfg: object) -> BoardConfig:
    """The ``board`` section of a loaded :class:`~psn_daemon.config.types.PsnConfig`
    (defaults when the config was built without the section parser)."""
    sections = getattr(cfg, "sections", {}) or {}
    b = sections.get("board")
    return b if isinstance(b, BoardConfig) else BoardConfig(source=getattr(cfg, "source", "<memory>"))
