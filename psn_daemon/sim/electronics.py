"""The simulated board's analogue front end and ADC (paper Sec. 2.1). Pure maths, no I/O.

The paper's board takes four sensor heads through "amplification, filtering, multiplexing and
gain scheduling" into the microcontroller's on-chip ADC, and rejects ambient light by
modulating the LEDs at 50 kHz behind a band-pass filter. This module models that chain for
one frame of ``m`` channels::

    truth h_i(t_i)  (mV, World.response at each channel's multiplexed instant t_i)
      + ambient residual  rejection * (ambient_mv + flicker_mv * sin(2 pi f_flicker t_i))
                          (ambient_mv changes at the ``faults.ambient_steps`` of the scenario)
      + input-referred noise  N(0, noise_mv_rms)
      * gains[g_i]                      (programmable amplifier, g_i = the channel's gain index)
      -> ADC: count = round(v / full_scale_mv * 2**adc_bits) + N(0, adc_noise_lsb_rms),
              clipped to [0, 2**adc_bits - 1]; saturated when the input reaches full scale
      -> gain scheduling for the channel's *next* conversion (auto-ranging with hysteresis)

Units: mV for signals (referred to the demodulator output at unity gain, the unit of eq. (1)'s
``h``), s for times, µs with an ``_us`` suffix for board ticks. The host recovers the signal as
``count * full_scale_mv / 2**adc_bits / gains[gain_idx]`` (:func:`counts_to_mv`); away from
saturation that is the input to within half an LSB of the gain used, plus the noise.

Gain scheduling: gains are ascending, index 0 the lowest. After each conversion the board looks
at the count: at or above ``up_fraction`` of full scale (or saturated) it steps to the next lower
gain; below ``down_fraction`` it steps to the next higher gain. The switch takes effect at the
channel's next conversion, as on a board that programs the amplifier from the previous reading,
so a fast approach can saturate one sample (flagged) before the range follows. Hysteresis holds
as long as ``down_fraction * max(gain ratio) < up_fraction`` (checked by the config), so a level
that triggers a step up lands below the step-down threshold at the new gain and never chatters.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

#: µs per s, for converting the multiplexer's slot (board ticks) to world time.
US_PER_S = 1_000_000


@dataclass(frozen=True)
class ElectronicsConfig:
    """The front end's parameters; the defaults are those of docs/simulated-board.md.

    :param adc_bits: ADC resolution, bits (12: counts 0..4095).
    :param full_scale_mv: ADC input range, mV (0..full scale).
    :param gains: amplifier gains, dimensionless, strictly ascending. With 3300 mV full scale the
        defaults give input ranges of 6600, 1650, 412 and 103 mV and an LSB (referred to the
        input) of 1.61, 0.40, 0.10 and 0.025 mV: 4000 mV near and 5 mV far both fit.
    :param up_fraction: a count at or above this fraction of full scale steps the gain down.
    :param down_fraction: a count below this fraction of full scale steps the gain up.
    :param auto_gain: auto-ranging on (the host may fix a channel's gain with SET_GAIN).
    :param initial_gain_idx: gain index of every channel at power-up (0: the lowest, safe).
    :param noise_mv_rms: white Gaussian electronic noise referred to the input, mV rms.
    :param adc_noise_lsb_rms: white Gaussian noise of the converter itself, LSB rms.
    :param ambient_mv: ambient light's photo signal at the receiver before the band-pass, mV.
    :param ambient_flicker_mv: amplitude of its lamp flicker, mV.
    :param ambient_flicker_hz: flicker frequency, Hz (100 Hz: 50 Hz mains lamps).
    :param ambient_rejection: fraction of the ambient signal that leaks through the 50 kHz
        demodulator (0.002 = -54 dB), dimensionless.
    :param ambient_overload_mv: ambient photo signal above which the receiver's front end leaves
        its linear range, mV: the channel is flagged AMBIENT_OVERLOAD and its modulated signal
        compresses by ``ambient_overload_mv / ambient`` (direct sunlight on a sensor head).
    :param mux_slot_us: time between two channels' conversions within a frame, µs.
    """

    adc_bits: int = 12
    full_scale_mv: float = 3300.0
    gains: tuple[float, ...] = (0.5, 2.0, 8.0, 32.0)
    up_fraction: float = 0.85
    down_fraction: float = 0.15
    auto_gain: bool = True
    initial_gain_idx: int = 0
    noise_mv_rms: float = 1.0
    adc_noise_lsb_rms: float = 0.3
    ambient_mv: float = 400.0
    ambient_flicker_mv: float = 150.0
    ambient_flicker_hz: float = 100.0
    ambient_rejection: float = 0.002
    ambient_overload_mv: float = 3000.0
    mux_slot_us: float = 50.0

    def __post_init__(self) -> None:
        problems = self.problems()
        if problems:
            raise ValueError("; ".join(problems))

    def problems(self) -> list[str]:
        """What is inconsistent in this configuration (empty when it is usable)."""
        out: list[str] = []
        if not 4 <= self.adc_bits <= 16:
            out.append(f"adc_bits must be 4..16 (the protocol carries 16-bit counts), got {self.adc_bits}")
        if not self.full_scale_mv > 0:
            out.append(f"full_scale_mv must be > 0, got {self.full_scale_mv}")
        if not self.gains or any(g <= 0 for g in self.gains):
            out.append(f"gains must be a non-empty list of positive numbers, got {list(self.gains)}")
        elif any(b <= a for a, b in zip(self.gains, self.gains[1:], strict=False)):
            out.append(f"gains must be strictly ascending, got {list(self.gains)}")
        elif len(self.gains) > 1:
            ratio = max(b / a for a, b in zip(self.gains, self.gains[1:], strict=False))
            if not self.down_fraction * ratio < self.up_fraction:
                out.append(
                    f"no hysteresis: down_fraction * largest gain ratio ({self.down_fraction} * "
                    f"{ratio:g}) must be below up_fraction ({self.up_fraction}), or the gain chatters")
        if not 0.0 < self.down_fraction < self.up_fraction <= 1.0:
            out.append(f"need 0 < down_fraction < up_fraction <= 1, got {self.down_fraction}, "
                       f"{self.up_fraction}")
        if self.gains and not 0 <= self.initial_gain_idx < len(self.gains):
            out.append(f"initial_gain_idx {self.initial_gain_idx} is not an index of the "
                       f"{len(self.gains)} gains")
        for name in ("noise_mv_rms", "adc_noise_lsb_rms", "ambient_mv", "ambient_flicker_mv",
                     "ambient_flicker_hz", "ambient_rejection", "mux_slot_us"):
            if not getattr(self, name) >= 0:
                out.append(f"{name} must be >= 0, got {getattr(self, name)}")
        if not self.ambient_overload_mv > 0:
            out.append(f"ambient_overload_mv must be > 0, got {self.ambient_overload_mv}")
        return out

    @property
    def max_count(self) -> int:
        """Largest ADC code, counts."""
        return (1 << self.adc_bits) - 1

    def lsb_mv(self, gain_idx: ArrayLike) -> FloatArray:
        """One LSB referred to the input at gain index ``gain_idx``, mV."""
        g = np.asarray(self.gains, dtype=float)[np.asarray(gain_idx)]
        return self.full_scale_mv / (1 << self.adc_bits) / g

    def range_mv(self, gain_idx: int) -> float:
        """Largest input that does not saturate at ``gain_idx``, mV."""
        return self.full_scale_mv / self.gains[gain_idx]


def counts_to_mv(counts: ArrayLike, gain_idx: ArrayLike, full_scale_mv: float, adc_bits: int,
                 gains: ArrayLike) -> FloatArray:
    """The host's conversion (PROTOCOL.md): ``signal_mV = count * full_scale_mv / 2**adc_bits /
    gains[gain_idx]``. Written here independently of the codec so a test can check both."""
    g = np.asarray(gains, dtype=float)[np.asarray(gain_idx, dtype=np.int64)]
    return np.asarray(counts, dtype=float) * (full_scale_mv / (1 << adc_bits)) / g


@dataclass(frozen=True)
class AmbientStep:
    """From scenario time ``at_s`` (s) on, the steady ambient light is ``ambient_mv`` (mV, the
    photo signal before the band-pass, in place of :attr:`ElectronicsConfig.ambient_mv`) on
    ``channels`` (indices; None: every channel): a lamp switched on or off, a shadow, the sun.
    The flicker stays as configured. Later steps override earlier ones."""

    at_s: float
    ambient_mv: float
    channels: tuple[int, ...] | None = None


def ambient_level_mv(t: ArrayLike, cfg: ElectronicsConfig,
                     steps: tuple[AmbientStep, ...] = ()) -> FloatArray:
    """The steady ambient light (no flicker) at ``t`` (s), mV: ``cfg.ambient_mv`` changed by
    ``steps`` (sorted by time). With a step that names ``channels``, ``t``'s last axis is the
    channel axis."""
    t = np.asarray(t, dtype=float)
    level = np.full(t.shape, cfg.ambient_mv)
    for s in steps:
        on = t >= s.at_s
        if s.channels is not None:
            if t.ndim == 0:
                raise ValueError("an ambient step on some channels needs per-channel times")
            sel = np.zeros(t.shape[-1], dtype=bool)
            sel[[c for c in s.channels if c < t.shape[-1]]] = True
            on &= sel
        level = np.where(on, s.ambient_mv, level)
    return level


def ambient_mv(t: ArrayLike, cfg: ElectronicsConfig,
               steps: tuple[AmbientStep, ...] = ()) -> FloatArray:
    """Ambient light's photo signal at the receiver, before the band-pass, at ``t`` (s), mV:
    the steady level (:func:`ambient_level_mv`) plus the lamps' flicker."""
    t = np.asarray(t, dtype=float)
    level = cfg.ambient_mv if not steps else ambient_level_mv(t, cfg, steps)
    amb = level + cfg.ambient_flicker_mv * np.sin(2.0 * math.pi * cfg.ambient_flicker_hz * t)
    return np.maximum(amb, 0.0)


def ambient_residual_mv(t: ArrayLike, cfg: ElectronicsConfig,
                        steps: tuple[AmbientStep, ...] = ()) -> FloatArray:
    """What ambient light leaves after the 50 kHz band-pass at time(s) ``t`` (s), mV (>= 0)."""
    return cfg.ambient_rejection * ambient_mv(t, cfg, steps)


def quantise(v_adc_mv: ArrayLike, cfg: ElectronicsConfig,
             adc_noise_lsb: ArrayLike = 0.0) -> tuple[IntArray, BoolArray]:
    """The ADC: input voltage (mV, after the amplifier) to ``(counts, saturated)``.

    Mid-tread rounding: code k covers ``[k - 1/2, k + 1/2)`` LSB, so an unsaturated reading is
    within half an LSB of its input. A reading is *saturated* when the input reaches the top
    code's upper edge (it clips there); negative inputs clip to 0 without the flag (a rectified
    demodulator output cannot go below zero, so 0 carries no information loss worth flagging).
    """
    x = np.asarray(v_adc_mv, dtype=float) / cfg.full_scale_mv * (1 << cfg.adc_bits)
    x = x + np.asarray(adc_noise_lsb, dtype=float)
    top = cfg.max_count
    saturated = x >= top + 0.5
    counts = np.clip(np.floor(x + 0.5), 0, top).astype(np.int64)
    return counts, saturated


def next_gain(counts: ArrayLike, saturated: ArrayLike, gain_idx: ArrayLike,
              cfg: ElectronicsConfig) -> IntArray:
    """Auto-ranging: the gain index each channel uses at its next conversion (see module doc)."""
    c = np.asarray(counts)
    g = np.asarray(gain_idx, dtype=np.int64)
    full = 1 << cfg.adc_bits
    down = (c >= cfg.up_fraction * full) | np.asarray(saturated, dtype=bool)
    up = c < cfg.down_fraction * full
    out = np.where(down, g - 1, np.where(up, g + 1, g))
    return np.clip(out, 0, len(cfg.gains) - 1).astype(np.int64)


@dataclass(frozen=True, eq=False)
class Conversion:
    """One frame of conversions, all arrays of shape (m,).

    :param counts: ADC codes, counts.
    :param gain_idx: the gain index each count was converted at.
    :param saturated: the channel clipped at full scale.
    :param overload: ambient light overloaded the channel's front end.
    :param t_s: each channel's conversion time in world time, s.
    :param input_mv: the signal at the amplifier input (truth + ambient residual + noise), mV,
        kept for tests and SIM_TRUTH.
    """

    counts: IntArray
    gain_idx: IntArray
    saturated: BoolArray
    overload: BoolArray
    t_s: FloatArray
    input_mv: FloatArray


class FrontEnd:
    """The stateful front end of ``m`` channels: holds each channel's gain index.

    :param cfg: the electronics parameters.
    :param m: number of channels.
    :param rng: the noise source (seed it for reproducible runs).
    :param ambient_steps: changes of the ambient light over scenario time (fault injection).
    """

    def __init__(self, cfg: ElectronicsConfig, m: int, rng: np.random.Generator,
                 ambient_steps: tuple[AmbientStep, ...] = ()) -> None:
        self.cfg = cfg
        self.m = m
        self.rng = rng
        self.ambient_steps = tuple(sorted(ambient_steps, key=lambda s: s.at_s))
        self._gain = np.full(m, cfg.initial_gain_idx, dtype=np.int64)
        self._fixed = np.full(m, -1, dtype=np.int64)   # -1: auto-ranging, else a fixed index
        if not cfg.auto_gain:
            self._fixed[:] = cfg.initial_gain_idx

    @property
    def gain_idx(self) -> IntArray:
        """Gain index of each channel's next conversion (a copy)."""
        return self._gain.copy()

    def reset(self) -> None:
        """Power-up state (a board reboot)."""
        self._gain[:] = self.cfg.initial_gain_idx
        self._fixed[:] = -1 if self.cfg.auto_gain else self.cfg.initial_gain_idx

    def set_gain(self, channel: int | None, gain_idx: int | None) -> None:
        """Fix a channel's gain (``gain_idx``) or return it to auto-ranging (None).

        ``channel`` None applies to every channel. Indices are checked by the caller (the
        firmware NACKs bad ones); an out-of-range one here is a programming error.
        """
        sel = slice(None) if channel is None else channel
        if gain_idx is None:
            self._fixed[sel] = -1
        else:
            if not 0 <= gain_idx < len(self.cfg.gains):
                raise ValueError(f"gain index {gain_idx} out of range 0..{len(self.cfg.gains) - 1}")
            self._fixed[sel] = gain_idx
            self._gain[sel] = gain_idx

    def channel_times(self, t_frame_s: float) -> FloatArray:
        """Each channel's conversion instant within a frame starting at ``t_frame_s``, s."""
        return t_frame_s + np.arange(self.m) * (self.cfg.mux_slot_us / US_PER_S)

    def convert(self, truth_mv: ArrayLike, t_s: ArrayLike) -> Conversion:
        """Convert one frame: ``truth_mv`` (m,) are the noiseless signals at times ``t_s`` (m,).

        Returns the counts at the current gains and schedules the next frame's gains.
        """
        conv = self.convert_batch(np.asarray(truth_mv, dtype=float)[None, :],
                                  np.asarray(t_s, dtype=float)[None, :])
        return Conversion(counts=conv.counts[0], gain_idx=conv.gain_idx[0],
                          saturated=conv.saturated[0], overload=conv.overload[0], t_s=conv.t_s[0],
                          input_mv=conv.input_mv[0])

    def convert_batch(self, truth_mv: ArrayLike, t_s: ArrayLike) -> Conversion:
        """Convert ``n`` consecutive frames at once: arrays of shape (n, m), frame by frame.

        Noise and the ADC transfer at every gain are computed vectorised; only the gain
        scheduling (each frame's gain depends on the previous frame's count) is walked in order.
        The result is the same as ``n`` calls of :meth:`convert` with the same noise.
        """
        cfg = self.cfg
        h = np.asarray(truth_mv, dtype=float)
        t = np.asarray(t_s, dtype=float)
        n, m = h.shape
        amb = ambient_mv(t, cfg, self.ambient_steps)
        overload = amb > cfg.ambient_overload_mv
        if overload.any():
            # The saturated receiver passes only part of the modulated signal.
            h = np.where(overload, h * cfg.ambient_overload_mv / np.maximum(amb, 1e-9), h)
        v_in = h + cfg.ambient_rejection * amb
        if cfg.noise_mv_rms > 0:
            v_in = v_in + self.rng.normal(0.0, cfg.noise_mv_rms, (n, m))
        adc_noise = (self.rng.normal(0.0, cfg.adc_noise_lsb_rms, (n, m))
                     if cfg.adc_noise_lsb_rms > 0 else np.zeros((n, m)))
        gains = np.asarray(cfg.gains, dtype=float)
        # Every channel's count at every gain: (n, m, G).
        all_counts, all_sat = quantise(v_in[..., None] * gains, cfg, adc_noise[..., None])
        full = 1 << cfg.adc_bits
        up_at, down_below = cfg.up_fraction * full, cfg.down_fraction * full
        top = len(gains) - 1
        fixed = self._fixed.tolist()
        g = self._gain.tolist()
        cl = all_counts.tolist()
        sl = all_sat.tolist()
        used = [[0] * m for _ in range(n)]
        for i in range(n):
            row_c, row_s, row_u = cl[i], sl[i], used[i]
            for c in range(m):
                gi = g[c]
                row_u[c] = gi
                if fixed[c] >= 0:
                    g[c] = fixed[c]
                    continue
                cnt = row_c[c][gi]
                if (cnt >= up_at or row_s[c][gi]) and gi > 0:          # see next_gain()
                    g[c] = gi - 1
                elif cnt < down_below and gi < top:
                    g[c] = gi + 1
        self._gain = np.asarray(g, dtype=np.int64)
        gidx = np.asarray(used, dtype=np.int64)
        counts = np.take_along_axis(all_counts, gidx[..., None], axis=2)[..., 0]
        sat = np.take_along_axis(all_sat, gidx[..., None], axis=2)[..., 0]
        return Conversion(counts=counts, gain_idx=gidx, saturated=sat, overload=overload, t_s=t,
                          input_mv=v_in)
