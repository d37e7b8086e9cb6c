"""The scenario's ``board:`` section: what the simulated board is and how its firmware behaves.

Registered in :data:`psn_daemon.sim.scenario.SCENARIO_SECTIONS`; absent means all defaults
(the defaults are a 4-channel, 12-bit board like the paper's, see docs/simulated-board.md). The
``faults:`` section lives in :mod:`psn_daemon.sim.faults`, the calibration ``sweep:`` in
:mod:`psn_daemon.sim.sweep`.

.. code-block:: yaml

    board:
      board_id: 1397968385        # u32 serial number reported in INFO
      firmware_version: [1, 0, 0]
      max_rate_hz: 5000           # highest START rate, Hz (INFO.max_rate_hz)
      status_period_s: 1.0        # STATUS every this many seconds (and on state changes)
      truth_every: 1              # SIM_TRUTH after every N-th SAMPLES; 0: never
      tx_buffer_bytes: 16384      # firmware transmit buffer; real-time mode drops when full
      at_end: stop                # at duration_s: stop streaming (stop) or go on (hold)
      clock:
        drift_ppm: 0.0            # board crystal error, ppm (+: board clock runs fast)
        start_us: 0               # µs counter at boot (4294000000 wraps 0.97 s after boot)
      electronics:                # the analogue front end, see psn_daemon.sim.electronics
        adc_bits: 12
        full_scale_mv: 3300.0
        gains: [0.5, 2.0, 8.0, 32.0]
        up_fraction: 0.85
        down_fraction: 0.15
        auto_gain: true
        initial_gain_idx: 0
        noise_rms_mv: 1.0         # input-referred electronic noise, mV rms
        adc_noise_rms_lsb: 0.3
        ambient_mv: 400.0         # ambient light's photo signal before the band-pass, mV
        ambient_flicker_mv: 150.0
        ambient_flicker_hz: 100.0
        ambient_rejection: 0.002  # fraction the 50 kHz demodulator lets through
        ambient_overload_mv: 3000.0  # ambient above this overloads the front end (flagged)
        mux_slot_us: 50.0         # µs between two channels' conversions in a sweep
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Literal

from psn_daemon.config.validate import Node
from psn_daemon.sim.electronics import ElectronicsConfig

log = logging.getLogger(__name__)

U32 = 1 << 32

_KEYS = ("board_id", "firmware_version", "max_rate_hz", "status_period_s", "truth_every",
         "tx_buffer_bytes", "at_end", "clock", "electronics")
_CLOCK_KEYS = ("drift_ppm", "start_us")
#: YAML key -> ElectronicsConfig field
_ELEC_KEYS = {
    "adc_bits": "adc_bits", "full_scale_mv": "full_scale_mv", "gains": "gains",
    "up_fraction": "up_fraction", "down_fraction": "down_fraction", "auto_gain": "auto_gain",
    "initial_gain_idx": "initial_gain_idx", "noise_rms_mv": "noise_mv_rms",
    "adc_noise_rms_lsb": "adc_noise_lsb_rms", "ambient_mv": "ambient_mv",
    "ambient_flicker_mv": "ambient_flicker_mv", "ambient_flicker_hz": "ambient_flicker_hz",
    "ambient_rejection": "ambient_rejection", "ambient_overload_mv": "ambient_overload_mv",
    "mux_slot_us": "mux_slot_us",
}


@dataclass(frozen=True)
class ClockConfig:
    """The board's free-running µs counter.

    :param drift_ppm: crystal error, ppm: the board counts ``1e6 * (1 + drift_ppm * 1e-6)``
        ticks per true second.
    :param start_us: counter value at boot, µs (u32; it wraps modulo 2**32).
    """

    drift_ppm: float = 0.0
    start_us: int = 0


@dataclass(frozen=True)
class BoardSimConfig:
    """The parsed ``board:`` section (see the module docstring for the YAML and defaults).

    :param board_id: serial number in INFO (u32).
    :param firmware_version: (major, minor, patch) in INFO.
    :param max_rate_hz: highest sweep rate START accepts, Hz.
    :param status_period_s: STATUS period, s.
    :param truth_every: send SIM_TRUTH after every N-th SAMPLES frame; 0 never.
    :param tx_buffer_bytes: firmware transmit buffer, bytes.
    :param at_end: ``stop``: streaming stops when the scenario's ``duration_s`` is reached
        (the board logs it and reports idle); ``hold``: it goes on, the world holding its end.
    :param clock: the board's µs counter.
    :param electronics: the analogue front end.
    """

    board_id: int = 0x5053_4E01
    firmware_version: tuple[int, int, int] = (1, 0, 0)
    max_rate_hz: int = 5000
    status_period_s: float = 1.0
    truth_every: int = 1
    tx_buffer_bytes: int = 16384
    at_end: Literal["stop", "hold"] = "stop"
    clock: ClockConfig = field(default_factory=ClockConfig)
    electronics: ElectronicsConfig = field(default_factory=ElectronicsConfig)


def parse_board(node: Node) -> BoardSimConfig:
    """Parse the ``board:`` section; ``{}`` or null gives the defaults.

    :raises ConfigError: naming the file, the key path and the expectation.
    """
    if node.value is None:
        return BoardSimConfig()
    f = node.mapping(optional=_KEYS)
    kw: dict[str, object] = {}
    if (n := f.opt("board_id")) is not None:
        kw["board_id"] = n.as_int(lo=0, hi=U32 - 1)
    if (n := f.opt("firmware_version")) is not None:
        parts = n.sequence()
        if len(parts) != 3:
            raise n.error(f"expected [major, minor, patch], got {n.value!r}")
        kw["firmware_version"] = tuple(p.as_int(lo=0, hi=255) for p in parts)
    if (n := f.opt("max_rate_hz")) is not None:
        kw["max_rate_hz"] = n.as_int(lo=1, hi=65535)
    if (n := f.opt("status_period_s")) is not None:
        kw["status_period_s"] = n.as_float(lo=0.01, hi=3600.0, unit="s")
    if (n := f.opt("truth_every")) is not None:
        kw["truth_every"] = n.as_int(lo=0, hi=1_000_000)
    if (n := f.opt("tx_buffer_bytes")) is not None:
        kw["tx_buffer_bytes"] = n.as_int(lo=512, hi=1 << 26)
    if (n := f.opt("at_end")) is not None:
        kw["at_end"] = n.as_str(choices=("stop", "hold"))
    if (n := f.opt("clock")) is not None:
        kw["clock"] = _parse_clock(n)
    if (n := f.opt("electronics")) is not None:
        kw["electronics"] = parse_electronics(n)
    return BoardSimConfig(**kw)  # type: ignore[arg-type]


def _parse_clock(node: Node) -> ClockConfig:
    f = node.mapping(optional=_CLOCK_KEYS)
    kw: dict[str, object] = {}
    if (n := f.opt("drift_ppm")) is not None:
        kw["drift_ppm"] = n.as_float(lo=-10_000.0, hi=10_000.0, unit="ppm")
    if (n := f.opt("start_us")) is not None:
        kw["start_us"] = n.as_int(lo=0, hi=U32 - 1)
    return ClockConfig(**kw)  # type: ignore[arg-type]


def parse_electronics(node: Node) -> ElectronicsConfig:
    """Parse ``board.electronics``; consistency problems (no hysteresis, ...) name the section."""
    f = node.mapping(optional=tuple(_ELEC_KEYS))
    kw: dict[str, object] = {}
    for key, attr in _ELEC_KEYS.items():
        n = f.opt(key)
        if n is None:
            continue
        if key == "adc_bits":
            kw[attr] = n.as_int(lo=4, hi=16)
        elif key == "initial_gain_idx":
            kw[attr] = n.as_int(lo=0, hi=15)
        elif key == "auto_gain":
            kw[attr] = n.as_bool()
        elif key == "gains":
            gains = n.as_floats(lo=0.0, lo_open=True, unit="dimensionless gain")
            if not 1 <= len(gains) <= 16:
                raise n.error(f"expected 1..16 gains (the protocol's 4-bit gain index), got {len(gains)}")
            kw[attr] = gains
        elif key in ("up_fraction", "down_fraction"):
            kw[attr] = n.as_float(lo=0.0, lo_open=True, hi=1.0, unit="fraction of full scale")
        elif key == "ambient_rejection":
            kw[attr] = n.as_float(lo=0.0, hi=1.0, unit="fraction")
        elif key == "full_scale_mv" or key == "ambient_overload_mv":
            kw[attr] = n.as_float(lo=0.0, lo_open=True, hi=1e6, unit="mV")
        elif key == "mux_slot_us":
            kw[attr] = n.as_float(lo=0.0, hi=65535.0 / 64, unit="µs")
        else:
            unit = {"noise_rms_mv": "mV rms", "adc_noise_rms_lsb": "LSB rms",
                    "ambient_flicker_hz": "Hz"}.get(key, "mV")
            kw[attr] = n.as_float(lo=0.0, hi=1e6, unit=unit)
    try:
        return ElectronicsConfig(**kw)  # type: ignore[arg-type]
    except ValueError as exc:
        raise node.error(str(exc)) from exc

