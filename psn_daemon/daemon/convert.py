"""Raw SAMPLES to calibrated signals: ADC count, gain index and the board's INFO to mV.

``signal_mV = count * full_scale_mv / 2**adc_bits / gains[gain_idx]`` (PROTOCOL.md, INFO), the
signal referred to the demodulator output at unity gain, which is what eq. (1)'s beta1 is
calibrated against. A channel flagged SATURATED or AMBIENT_OVERLOAD, or with a gain index the
board's table does not have, or absent from the sweep, yields NaN: the EKF counts it as missing
rather than fusing a clipped value. No I/O.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from firmware_protocol.messages import PROTOCOL_VERSION, ChannelFlag, Info, Samples
from psn_daemon.config.board import BoardConfig
from psn_daemon.config.types import PsnConfig
from psn_daemon.errors import ConfigError, HandshakeError

log = logging.getLogger(__name__)

_BAD_FLAGS = int(ChannelFlag.SATURATED | ChannelFlag.AMBIENT_OVERLOAD)


def sensor_channels(cfg: PsnConfig, board: BoardConfig) -> tuple[int, ...]:
    """The board channel of each configured sensor, in the config's sensor order.

    :raises ConfigError: if ``board.channels`` names an unknown sensor or leaves one out.
    """
    names = cfg.sensor_names
    if board.channels is None:
        return tuple(range(len(names)))
    mapping = dict(board.channels)
    unknown = sorted(set(mapping) - set(names))
    if unknown:
        raise ConfigError(f"names sensors not in the config: {', '.join(unknown)}",
                          path=board.source, key="board.channels")
    missing = [n for n in names if n not in mapping]
    if missing:
        raise ConfigError(f"no channel for sensor(s) {', '.join(missing)}",
                          path=board.source, key="board.channels")
    return tuple(mapping[n] for n in names)


def check_info(cfg: PsnConfig, board: BoardConfig, info: Info) -> None:
    """Check the board's INFO against the config; every message names both sides.

    :raises HandshakeError: another protocol version, channel count too small for the mapping,
        a gains table different from ``board.gains``, a fixed gain index the board lacks, or a
        rate above its maximum.
    """
    chans = sensor_channels(cfg, board)
    src = board.source
    if info.protocol_version != PROTOCOL_VERSION:
        raise HandshakeError(
            f"this host speaks protocol version {PROTOCOL_VERSION}, but the board "
            f"(id {info.board_id}, firmware {'.'.join(map(str, info.firmware_version))}) "
            f"reports version {info.protocol_version}; update the firmware or the host")
    if max(chans) >= info.n_channels:
        raise HandshakeError(
            f"the config ({src}) has {len(chans)} sensors on channels up to {max(chans)}, "
            f"but the board (id {info.board_id}) reports {info.n_channels} channels")
    if board.gains is not None:
        got = tuple(float(np.float32(g)) for g in info.gains)
        want = tuple(float(np.float32(g)) for g in board.gains)
        if got != want:
            raise HandshakeError(
                f"the config ({src}, board.gains) expects gains {list(board.gains)}, "
                f"but the board (id {info.board_id}) reports {list(info.gains)}")
    if board.gain_mode == "fixed" and board.gain_idx >= len(info.gains):
        raise HandshakeError(
            f"the config ({src}, board.gain_idx) asks for gain index {board.gain_idx}, "
            f"but the board (id {info.board_id}) has {len(info.gains)} gains")
    rate = board.rate_hz if board.rate_hz is not None else cfg.filter.rate_hz
    if info.max_rate_hz and rate > info.max_rate_hz:
        raise HandshakeError(
            f"the config ({src}) asks for {rate:g} Hz, but the board (id {info.board_id}) "
            f"allows at most {info.max_rate_hz} Hz")


class Converter:
    """Turns :class:`Samples` into signals in mV, in the config's sensor order.

    :param info: the board's INFO (full scale, ADC bits, gains table).
    :param channels: board channel of each sensor (see :func:`sensor_channels`).

    :meth:`signals` is the per-frame path: plain Python floats, because for the handful of
    values in a sweep that is several times faster than building numpy arrays (and the scalar
    EKF takes a list). :meth:`raw` gives the counts and gain indices in sensor order, for sinks
    that inspect each step.
    """

    def __init__(self, info: Info, channels: tuple[int, ...]) -> None:
        self.channels = channels
        self.m = len(channels)
        # mV per count at each gain index, plus NaN entries for gain indices the table lacks
        # (the wire field has 16 values), so a bad index is one lookup, not a branch.
        scale = [math.nan] * 16
        for i, g in enumerate(info.gains):
            scale[i] = info.full_scale_mv / float(1 << info.adc_bits) / g
        self._scale = scale
        self._pos_cache: dict[tuple[int, ...], tuple[int, ...]] = {}

    def _positions(self, frame_channels: tuple[int, ...]) -> tuple[int, ...]:
        """Index into the frame's arrays for each sensor, -1 where its channel is absent."""
        pos = self._pos_cache.get(frame_channels)
        if pos is None:
            where = {c: i for i, c in enumerate(frame_channels)}
            pos = tuple(where.get(c, -1) for c in self.channels)
            if len(self._pos_cache) < 64:
                self._pos_cache[frame_channels] = pos
        return pos

    def signals(self, s: Samples) -> tuple[list[float], bool]:
        """Signals in mV per sensor (NaN where unusable) and whether a channel was saturated or
        overloaded."""
        sc = self._scale
        if s.channels == self.channels:  # the usual case: sensor i on the i-th channel sent
            sig = [c * sc[g] for c, g in zip(s.counts, s.gain_idx, strict=True)]
            flags = s.flags
        else:
            pos = self._positions(s.channels)
            counts, gains, fl = s.counts, s.gain_idx, s.flags
            sig = [math.nan if p < 0 else counts[p] * sc[gains[p]] for p in pos]
            flags = tuple(0 if p < 0 else fl[p] for p in pos)
        saturated = False
        if any(flags):
            for i, f in enumerate(flags):
                if f & _BAD_FLAGS:
                    sig[i] = math.nan
                    saturated = True
        return sig, saturated

    def raw(self, s: Samples) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """The raw counts and gain indices per sensor, in sensor order (0 where the sensor's
        channel is absent from the sweep): the frame's own tuples in the usual case."""
        if s.channels == self.channels:
            return s.counts, s.gain_idx
        pos = self._positions(s.channels)
        return (tuple(0 if p < 0 else s.counts[p] for p in pos),
                tuple(0 if p < 0 else s.gain_idx[p] for p in pos))

