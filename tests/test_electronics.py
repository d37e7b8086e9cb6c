"""The simulated board's front end (paper Sec. 2.1): the host can undo it, and it ranges."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import firmware_protocol as fp
from psn_daemon.sim.electronics import (
    ElectronicsConfig,
    FrontEnd,
    ambient_residual_mv,
    counts_to_mv,
    next_gain,
    quantise,
)

#: The front end without noise and ambient light: what is left is gain and quantisation.
CLEAN = ElectronicsConfig(noise_mv_rms=0.0, adc_noise_lsb_rms=0.0, ambient_mv=0.0,
                          ambient_flicker_mv=0.0)


def _settle(fe: FrontEnd, h: np.ndarray, frames: int = 8) -> None:
    t = np.zeros_like(h)
    for _ in range(frames):
        fe.convert(h, t)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(0.0, 6500.0), min_size=4, max_size=4))
def test_host_recovers_signal_within_one_lsb(signals: list[float]) -> None:
    """count, gain index and the INFO gain table give back the input to within one LSB."""
    h = np.array(signals)
    fe = FrontEnd(CLEAN, 4, np.random.default_rng(0))
    _settle(fe, h)
    conv = fe.convert(h, np.zeros(4))
    assert not conv.saturated.any()
    info = fp.Info(1, (1, 0, 0), 1, 4, CLEAN.adc_bits, 1000, CLEAN.full_scale_mv, CLEAN.gains)
    for i in range(4):
        # The codec's own conversion (f32 gains on the wire) and ours agree.
        got = info.count_to_mv(int(conv.counts[i]), int(conv.gain_idx[i]))
        assert got == pytest.approx(float(counts_to_mv(conv.counts[i], conv.gain_idx[i],
                                                       CLEAN.full_scale_mv, CLEAN.adc_bits,
                                                       CLEAN.gains)), rel=1e-6)
        lsb = float(CLEAN.lsb_mv(conv.gain_idx[i]))
        assert abs(got - h[i]) <= lsb


def test_auto_ranging_picks_the_finest_gain_that_fits() -> None:
    """Far (5 mV) uses the highest gain, near (4000 mV) the lowest; none saturates."""
    h = np.array([5.0, 150.0, 900.0, 4000.0])
    fe = FrontEnd(CLEAN, 4, np.random.default_rng(0))
    _settle(fe, h)
    conv = fe.convert(h, np.zeros(4))
    assert conv.gain_idx.tolist() == [3, 2, 1, 0]
    assert not conv.saturated.any()
    # Each is within the gain's range and above the step-up threshold or at the top gain.
    for i, g in enumerate(conv.gain_idx):
        assert h[i] < CLEAN.range_mv(int(g))
    lsb_far = float(CLEAN.lsb_mv(3))
    assert lsb_far < 0.03     # 5 mV is resolved to better than 1 %


def test_gain_hysteresis_does_not_chatter() -> None:
    """A level inside the hysteresis band keeps whichever gain it arrived with."""
    cfg = CLEAN
    # At gain 32 (index 3) full scale is 103 mV; step down above 0.85 FS = 87.7 mV.
    # At gain 8 (index 2) step up below 0.15 FS = 61.9 mV. 75 mV is inside the band.
    fe_up = FrontEnd(cfg, 1, np.random.default_rng(0))
    fe_up.set_gain(0, 3)
    fe_up.set_gain(0, None)
    fe_dn = FrontEnd(cfg, 1, np.random.default_rng(0))
    fe_dn.set_gain(0, 2)
    fe_dn.set_gain(0, None)
    for _ in range(20):
        a = fe_up.convert(np.array([75.0]), np.zeros(1))
        b = fe_dn.convert(np.array([75.0]), np.zeros(1))
        assert a.gain_idx[0] == 3 and b.gain_idx[0] == 2
    # Outside the band both move: above it to index 2, below it to index 3.
    for _ in range(3):
        fe_up.convert(np.array([95.0]), np.zeros(1))
    assert fe_up.gain_idx[0] == 2
    for _ in range(3):
        fe_dn.convert(np.array([50.0]), np.zeros(1))
    assert fe_dn.gain_idx[0] == 3


def test_fast_approach_saturates_one_sample_then_ranges_down() -> None:
    fe = FrontEnd(CLEAN, 1, np.random.default_rng(0))
    _settle(fe, np.array([20.0]))
    assert fe.gain_idx[0] == 3
    first = fe.convert(np.array([3000.0]), np.zeros(1))
    assert first.saturated[0] and first.counts[0] == CLEAN.max_count
    flags = [fe.convert(np.array([3000.0]), np.zeros(1)).saturated[0] for _ in range(4)]
    assert flags[-1] is np.False_ or not flags[-1]
    assert fe.gain_idx[0] == 0


def test_beyond_the_lowest_gain_saturation_is_flagged() -> None:
    fe = FrontEnd(CLEAN, 1, np.random.default_rng(0))
    _settle(fe, np.array([9000.0]))
    conv = fe.convert(np.array([9000.0]), np.zeros(1))
    assert conv.gain_idx[0] == 0 and conv.saturated[0] and conv.counts[0] == 4095


def test_quantise_is_mid_tread_and_clips() -> None:
    counts, sat = quantise(np.array([-5.0, 0.0, 0.8056640625 * 0.49, 3300.0, 3299.0]), CLEAN)
    assert counts.tolist()[:3] == [0, 0, 0]
    assert counts[3] == 4095 and sat[3]
    assert counts[4] == 4095 and not sat[4]


def test_noise_is_about_one_mv_rms_referred_to_the_input() -> None:
    cfg = dataclasses.replace(CLEAN, noise_mv_rms=1.0, adc_noise_lsb_rms=0.3)
    fe = FrontEnd(cfg, 1, np.random.default_rng(1))
    h = np.full((4000, 1), 50.0)
    conv = fe.convert_batch(h, np.zeros_like(h))
    y = counts_to_mv(conv.counts, conv.gain_idx, cfg.full_scale_mv, cfg.adc_bits, cfg.gains)[200:]
    assert abs(np.mean(y) - 50.0) < 0.1
    assert 0.9 < np.std(y) < 1.15


def test_ambient_residual_is_small_and_flickers_per_channel() -> None:
    cfg = ElectronicsConfig()
    t = np.linspace(0.0, 0.02, 2001)
    r = ambient_residual_mv(t, cfg)
    assert r.min() > 0.0 and r.max() < 2.0          # < 2 mV of a 5..4000 mV signal
    assert r.max() - r.min() > 0.4                  # 100 Hz flicker leaks through
    fe = FrontEnd(cfg, 4, np.random.default_rng(0))
    times = fe.channel_times(0.0025)
    assert np.allclose(np.diff(times), cfg.mux_slot_us * 1e-6)


def test_ambient_overload_is_flagged_and_compresses() -> None:
    cfg = dataclasses.replace(CLEAN, ambient_mv=6000.0, ambient_rejection=0.0)
    fe = FrontEnd(cfg, 1, np.random.default_rng(0))
    _settle(fe, np.array([1000.0]))
    conv = fe.convert(np.array([1000.0]), np.zeros(1))
    assert conv.overload[0]
    assert conv.input_mv[0] == pytest.approx(500.0)


def test_batch_equals_frame_by_frame() -> None:
    rng_h = np.random.default_rng(5)
    h = np.exp(rng_h.uniform(np.log(3.0), np.log(5000.0), (300, 4)))
    t = np.arange(300)[:, None] * 1e-3 + np.arange(4) * 5e-5
    a = FrontEnd(ElectronicsConfig(), 4, np.random.default_rng(9)).convert_batch(h, t)
    # Same noise draws frame by frame require the same RNG stream order, so compare the
    # noiseless path instead.
    fa = FrontEnd(CLEAN, 4, np.random.default_rng(0))
    fb = FrontEnd(CLEAN, 4, np.random.default_rng(0))
    batch = fa.convert_batch(h, t)
    single = [fb.convert(h[i], t[i]) for i in range(300)]
    assert np.array_equal(batch.counts, np.array([s.counts for s in single]))
    assert np.array_equal(batch.gain_idx, np.array([s.gain_idx for s in single]))
    assert a.counts.shape == (300, 4)


def test_next_gain_matches_the_sequential_scheduler() -> None:
    counts = np.array([4000, 100, 2000, 3500])
    sat = np.array([True, False, False, False])
    out = next_gain(counts, sat, np.array([2, 1, 1, 0]), CLEAN)
    assert out.tolist() == [1, 2, 1, 0]


@pytest.mark.parametrize("kw, fragment", [
    ({"gains": (2.0, 1.0)}, "ascending"),
    ({"gains": (1.0, 10.0)}, "hysteresis"),
    ({"down_fraction": 0.9, "up_fraction": 0.8}, "down_fraction < up_fraction"),
    ({"adc_bits": 20}, "adc_bits"),
])
def test_inconsistent_configs_are_rejected(kw: dict, fragment: str) -> None:
    with pytest.raises(ValueError, match=fragment):
        ElectronicsConfig(**kw)
