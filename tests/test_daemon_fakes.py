"""Helpers shared by the daemon tests (a fake board that speaks firmware_protocol), plus tests
of the helpers themselves so that a broken fake cannot make the daemon tests pass vacuously.

``FakeBoard`` produces the wire bytes a board would send for a stationary cylinder: signals from
the model's h(x) (eq. (1)/(2)) turned into ADC counts with the INFO conversion, so the daemon's
estimates can be checked against a known truth.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from firmware_protocol import Ack, Info, Samples, SimTruth, StreamDecoder, encode_frame
from psn_daemon.config import load_config
from psn_daemon.config.types import PsnConfig
from psn_daemon.model.measurement import SensorArray, measure

ROOT = Path(__file__).resolve().parent.parent
PSN4 = ROOT / "config" / "psn4.yaml"
X_TRUE = np.array([3.0, 0.0, 70.0, 0.0, 1.0])


def psn4() -> PsnConfig:
    return load_config(PSN4)


def make_info(n_channels: int = 4, gains: tuple[float, ...] = (1.0, 2.0, 4.0, 8.0),
              protocol_version: int = 1) -> Info:
    return Info(protocol_version=protocol_version, firmware_version=(1, 0, 0), board_id=42,
                n_channels=n_channels, adc_bits=16, max_rate_hz=2000, full_scale_mv=3300.0,
                gains=gains, simulated=True)


@dataclass
class FakeBoard:
    """Generates SAMPLES frames for a stationary object at ``x_true`` (noise-free, gain 0)."""

    cfg: PsnConfig
    info: Info = field(default_factory=make_info)
    x_true: np.ndarray = field(default_factory=lambda: X_TRUE.copy())
    period_us: int = 1000
    seq: int = 0
    t_us: int = 1_000_000

    def counts(self) -> tuple[int, ...]:
        h = measure(self.x_true, SensorArray.from_config(self.cfg)).h
        lsb_mv = self.info.full_scale_mv / 2 ** self.info.adc_bits / self.info.gains[0]
        return tuple(round(float(v) / lsb_mv) for v in h)

    def frame(self, msg: object) -> bytes:
        wire = encode_frame(msg, self.seq & 0xFFFFFFFF)
        self.seq += 1
        return wire

    def info_frame(self) -> bytes:
        return self.frame(self.info)

    def ack(self, cmd_type: int, cmd_seq: int = 0) -> bytes:
        return self.frame(Ack(cmd_type, cmd_seq))

    def samples(self, n: int, *, skip_seq: int = 0, truth: bool = False) -> bytes:
        """``n`` consecutive SAMPLES frames, one period apart (u32-wrapped time)."""
        counts = self.counts()
        m = len(counts)
        out = bytearray()
        for _ in range(n):
            self.seq += skip_seq
            s = Samples(t_us=self.t_us & 0xFFFFFFFF, channels=tuple(range(m)),
                        offsets_us=tuple(10 * i for i in range(m)), counts=counts,
                        gain_idx=(0,) * m, flags=(0,) * m)
            out += self.frame(s)
            if truth:
                x = self.x_true
                out += self.frame(SimTruth(self.t_us & 0xFFFFFFFF, *map(float, x)))
            self.t_us += self.period_us
        return bytes(out)


def test_fake_board_frames_decode_to_the_model_signals() -> None:
    cfg = psn4()
    b = FakeBoard(cfg)
    frames = StreamDecoder().feed(b.info_frame() + b.samples(3))
    assert [type(f.msg).__name__ for f in frames] == ["Info", "Samples", "Samples", "Samples"]
    s = frames[1].msg
    h = measure(X_TRUE, SensorArray.from_config(cfg)).h
    mv = np.array([b.info.count_to_mv(c, 0) for c in s.counts])
    assert np.all(h > 10.0)  # the object is in view of every sensor
    assert np.allclose(mv, h, atol=0.06)  # one LSB is 0.05 mV
    assert frames[2].msg.t_us - frames[1].msg.t_us == 1000
