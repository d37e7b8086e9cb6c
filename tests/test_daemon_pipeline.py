"""Pipeline: wire bytes -> estimates, independent of chunking, with gap / reboot handling."""

from __future__ import annotations

import ast
import dataclasses
import itertools
import logging
import math
from pathlib import Path

import numpy as np
import pytest
from test_daemon_fakes import X_TRUE, FakeBoard, make_info, psn4

from firmware_protocol import VERSION_RUN, Ping, StreamDecoder, encode_frame
from firmware_protocol.messages import Ack, BoardState, ErrorCode, Log, Nack, Samples, Status
from psn_daemon.config.board import BoardConfig
from psn_daemon.daemon.pipeline import Pipeline
from psn_daemon.errors import ConfigError, HandshakeError
from psn_daemon.estimation.fast_ekf import FastEkf
from psn_daemon.estimation.tuning import transition
from psn_daemon.messages import EstimateFlag, TrackState
from psn_daemon.model.measurement import SensorArray, measure
from psn_daemon.sinks.base import Sink


def _same(a: object, c: object) -> bool:
    """Two estimates bit for bit (NaN where the supervisor publishes no state)."""
    return (np.array_equal(a.x, c.x, equal_nan=True)  # type: ignore[attr-defined]
            and np.array_equal(a.P, c.P, equal_nan=True)  # type: ignore[attr-defined]
            and np.array_equal(a.nis, c.nis, equal_nan=True)  # type: ignore[attr-defined]
            and a.track == c.track)  # type: ignore[attr-defined]


class Collect(Sink):
    def __init__(self, detail: bool = False) -> None:
        self.raw: list[bytes] = []
        self.est: list[object] = []
        self.details: list[object] = []
        self.events: list[tuple[str, str]] = []
        self.truth: list[int] = []
        self.wants_detail = detail

    def on_raw(self, wire: bytes, t_host_ns: int) -> None:
        self.raw.append(wire)

    def on_estimate(self, est, detail=None) -> None:  # type: ignore[no-untyped-def]
        self.est.append(est)
        self.details.append(detail)

    def on_event(self, t_board_us, level, text) -> None:  # type: ignore[no-untyped-def]
        self.events.append((level, text))

    def on_truth(self, t_board_us, x_true) -> None:  # type: ignore[no-untyped-def]
        self.truth.append(t_board_us)


def test_converges_to_the_true_state_and_first_is_reinit() -> None:
    cfg = psn4()
    b = FakeBoard(cfg)
    p = Pipeline(cfg)
    ests = p.feed(b.info_frame() + b.samples(2000), 0)
    assert len(ests) == 2000
    assert ests[0].flags & EstimateFlag.REINIT
    assert not any(e.flags & EstimateFlag.REINIT for e in ests[1:])
    x = ests[-1].x
    assert abs(x[0] - X_TRUE[0]) < 1.0 and abs(x[2] - X_TRUE[2]) < 1.0
    assert ests[-1].n_used == 4
    assert ests[1].t_board_us - ests[0].t_board_us == 1000
    assert p.counters.samples == 2000 and p.counters.reinits == 1
    assert math.isfinite(p.counters.nis_avg) and p.counters.dof_avg == 4.0


def test_nis_average_skips_the_burn_in_after_the_lock() -> None:
    cfg = psn4()
    b = FakeBoard(cfg)
    p = Pipeline(cfg)
    burn_in = p.estimator.sup.scfg.nis_burn_in
    ests = p.feed(b.info_frame(), 0)
    while not ests or ests[-1].track != TrackState.TRACKING:
        ests = p.feed(b.samples(1), 0)
        assert math.isnan(p.counters.nis_avg)
    p.feed(b.samples(burn_in), 0)
    assert math.isnan(p.counters.nis_avg)
    p.feed(b.samples(1), 0)
    assert math.isfinite(p.counters.nis_avg) and p.counters.dof_avg == 4.0


def test_result_does_not_depend_on_chunking() -> None:
    cfg = psn4()
    wire = (b := FakeBoard(cfg)).info_frame() + b.samples(300)
    whole = Pipeline(cfg).feed(wire, 0)
    p = Pipeline(cfg)
    rng = np.random.default_rng(1)
    pieces = []
    i = 0
    while i < len(wire):
        n = int(rng.integers(1, 40))
        pieces += p.feed(wire[i:i + n], i)
        i += n
    assert len(pieces) == len(whole)
    for a, c in zip(whole, pieces, strict=True):
        assert _same(a, c) and a.seq == c.seq


def test_raw_frames_reach_sinks_and_replay_bit_for_bit() -> None:
    cfg = psn4()
    wire = (b := FakeBoard(cfg)).info_frame() + b.samples(100, truth=True)
    sink = Collect()
    live = Pipeline(cfg, sinks=[sink]).feed(wire, 123)
    assert b"".join(sink.raw) == wire
    assert len(sink.truth) == 100
    again = Pipeline(cfg, sinks=[Collect(detail=True)])
    replayed = [e for w in sink.raw for e in again.feed(w, 123)]
    assert [e.seq for e in replayed] == [e.seq for e in live]
    assert all(_same(a, c) for a, c in zip(live, replayed, strict=True))


def test_detail_sinks_get_step_detail() -> None:
    cfg = psn4()
    b = FakeBoard(cfg)
    sink, plain = Collect(detail=True), Collect()
    Pipeline(cfg, sinks=[sink, plain]).feed(b.info_frame() + b.samples(5), 0)
    d = sink.details[-1]
    assert d is not None and len(d.signal) == len(d.counts) == len(d.status) == 4 and np.all(d.used)
    assert np.all(np.isfinite(d.innovation)) and d.loop_us > 0     # the step before's
    assert plain.details[-1] is None


def test_detail_at_the_sinks_rate_and_on_every_notable_step() -> None:
    """A sink asking for 200 Hz at a 1 kHz board gets a detail every 5 ms of board time, at the
    re-initialisation and the step after it, and at a gain switch and the step after; None on
    the other steps. Each detail's loop time is the longest step since the previous detail (so
    no spike is skipped). A sink asking for every step gets one at every step."""
    cfg = psn4()
    b = FakeBoard(cfg)
    rated, every = Collect(detail=True), Collect(detail=True)
    rated.detail_rate_hz = 200.0
    p = Pipeline(cfg, sinks=[rated])
    wire = b.info_frame() + b.samples(100)
    switched = Samples(t_us=b.t_us, channels=(0, 1, 2, 3), offsets_us=(0, 10, 20, 30),
                       counts=b.counts(), gain_idx=(1, 0, 0, 0), flags=(0, 0, 0, 0))
    wire += b.frame(switched)
    b.t_us += b.period_us
    wire += b.samples(20)
    p.feed(wire, 0)
    full = [d is not None for d in rated.details]
    assert len(full) == 121 and full[0] and full[1]            # re-init and the step after
    assert full[100] and full[101] and full[102]               # the gain switch, after, back
    t = [e.t_board_us for e in rated.est]
    k = [u // 5000 for u in t]
    for i in range(2, 100):
        assert full[i] == (k[i] != k[i - 1]), i                 # else one per 5 ms
    assert sum(full) < 40
    steps_us = p.latency._buf[:121] * 1e-3                  # every step's loop time, in order
    at = [i for i, f in enumerate(full) if f]
    assert math.isnan(rated.details[0].loop_us)
    for prev, i in itertools.pairwise(at):
        assert rated.details[i].loop_us == pytest.approx(steps_us[prev:i].max()), i
    Pipeline(cfg, sinks=[every]).feed(wire, 0)
    assert all(d is not None for d in every.details) and len(every.details) == 121


def test_step_detail_is_the_filters_own_and_leaves_estimates_unchanged() -> None:
    """While tracking, a step's detail is the EKF's at its prior: h_pred is eq. (4)'s h at the
    previous posterior predicted over the step (eq. (3)), the innovation is the signal less it
    for the used sensors, the masks agree with n_used; counts and gains are those on the wire;
    each detail owns its values; the estimates equal those of a pipeline without detail sinks,
    bit for bit."""
    cfg = psn4()
    b = FakeBoard(cfg)
    wire = b.info_frame() + b.samples(300)
    sink = Collect(detail=True)
    p = Pipeline(cfg, sinks=[sink])
    live = p.feed(wire, 0)
    plain = Pipeline(cfg).feed(wire, 0)
    assert len(live) == len(plain) == 300
    assert all(_same(a, c) for a, c in zip(live, plain, strict=True))
    arr = SensorArray.from_config(cfg)
    checked = 0
    for prev, est, d in zip(sink.est, sink.est[1:], sink.details[1:], strict=False):
        assert d is not None
        if prev.track != TrackState.TRACKING or est.track != TrackState.TRACKING:  # type: ignore[attr-defined]
            continue
        tau = (est.t_board_us - prev.t_board_us) * 1e-6  # type: ignore[attr-defined]
        meas = measure(transition(tau) @ prev.x, arr)  # type: ignore[attr-defined]
        np.testing.assert_allclose(d.h_pred, meas.h, rtol=1e-9)
        used = np.asarray(d.used)
        assert used.sum() == est.n_used  # type: ignore[attr-defined]
        np.testing.assert_allclose(np.asarray(d.innovation)[used],
                                   (np.asarray(d.signal) - np.asarray(d.h_pred))[used], rtol=1e-12)
        checked += 1
    assert checked > 250
    d0, d1 = sink.details[0], sink.details[1]
    assert d0.h_pred is not d1.h_pred and d0.status is not d1.status  # type: ignore[union-attr]
    assert d0.signal is not d1.signal  # type: ignore[union-attr]
    wire_samples = [f.msg for f in StreamDecoder().feed(wire) if isinstance(f.msg, Samples)]
    assert [list(d.counts) for d in sink.details] == [list(s.counts) for s in wire_samples]  # type: ignore[union-attr]
    assert [list(d.gain_idx) for d in sink.details] == [list(s.gain_idx) for s in wire_samples]  # type: ignore[union-attr]


def test_sequence_gap_is_a_longer_prediction() -> None:
    cfg = psn4()
    b = FakeBoard(cfg)
    p = Pipeline(cfg)
    p.feed(b.info_frame() + b.samples(50), 0)
    b.t_us += 5 * b.period_us  # five frames lost on the line
    b.seq += 5
    ests = p.feed(b.samples(3), 0)
    assert ests[0].flags & EstimateFlag.SEQ_GAP and not ests[0].flags & EstimateFlag.REINIT
    assert ests[0].t_board_us - 1_000_000 == 55 * 1000
    assert p.refresh_counters().lost_frames == 5 and p.counters.seq_gaps == 1
    assert not ests[1].flags & EstimateFlag.SEQ_GAP


def test_gap_prediction_matches_the_filter_stepped_over_the_real_tau() -> None:
    """Independent check of tau: the tracking EKF, copied before a gap, stepped by hand at the
    board times, gives the same states bit for bit."""
    cfg = psn4()
    b = FakeBoard(cfg)
    p = Pipeline(cfg)
    p.feed(b.info_frame() + b.samples(200), 0)
    trk = p.estimator.sup.track
    assert trk is not None and p.estimator.sup.state == TrackState.TRACKING
    ref = FastEkf(cfg)
    ref.reset(x0=trk.ekf.x, P0=trk.ekf.P)
    ref.t = trk.ekf.t
    b.t_us += 7 * b.period_us
    b.seq += 7
    ests = p.feed(b.samples(5), 0)
    y = np.array([b.info.count_to_mv(c, 0) for c in b.counts()])
    times = [1_207_000 + 1000 * i for i in range(5)]
    for e, t_us in zip(ests, times, strict=True):
        r = ref.step(t_us * 1e-6, y)
        assert e.t_board_us == t_us and e.track == TrackState.TRACKING
        assert np.array_equal(e.x, r.x)
    assert np.array_equal(trk.ekf.P, r.P)


def test_board_time_wraps_without_reinit() -> None:
    cfg = psn4()
    b = FakeBoard(cfg, t_us=2**32 - 5000)
    p = Pipeline(cfg)
    ests = p.feed(b.info_frame() + b.samples(10), 0)
    assert [e.t_board_us - ests[0].t_board_us for e in ests] == [1000 * i for i in range(10)]
    assert ests[-1].t_board_us > 2**32
    assert p.counters.reinits == 1


@pytest.mark.parametrize("how", ["seq_restart", "time_back", "big_gap"])
def test_reboot_or_long_gap_reinitialises(how: str) -> None:
    cfg = psn4()
    b = FakeBoard(cfg, seq=1000)
    sink = Collect()
    p = Pipeline(cfg, sinks=[sink])
    p.feed(b.info_frame() + b.samples(100), 0)
    if how == "seq_restart":
        b.seq, b.t_us = 0, 500
    elif how == "time_back":
        b.t_us = 500
    else:
        b.t_us += 2_000_000  # 2 s > max_gap_s 0.5 s
    ests = p.feed(b.samples(5), 0)
    assert ests[0].flags & EstimateFlag.REINIT
    assert not ests[1].flags & EstimateFlag.REINIT
    assert p.counters.reinits == 2
    assert p.counters.reboots == (0 if how == "big_gap" else 1)
    assert p.counters.time_gaps == (1 if how == "big_gap" else 0)
    assert any("supervisor restarted" in t for _, t in sink.events)
    if how != "big_gap":
        assert ests[0].t_board_us == 500


def test_garbage_and_crc_errors_are_counted_and_skipped() -> None:
    cfg = psn4()
    b = FakeBoard(cfg)
    p = Pipeline(cfg)
    good = b.samples(10)
    bad = bytearray(b.samples(1))
    bad[5] ^= 0x55
    junk = bytes(range(1, 200)) + b"\x00"
    ests = p.feed(b.info_frame() + good + bytes(bad) + junk + b.samples(10), 0)
    assert len(ests) == 20
    c = p.refresh_counters()
    assert c.crc_errors + c.frame_errors >= 1 and c.garbage_bytes >= 199
    assert ests[10].flags & EstimateFlag.SEQ_GAP  # the corrupted frame is a lost frame


def test_saturated_channel_is_not_fused() -> None:
    cfg = psn4()
    b = FakeBoard(cfg)
    p = Pipeline(cfg)
    from firmware_protocol import Samples
    p.feed(b.info_frame(), 0)
    s = Samples(t_us=5, channels=(0, 1, 2, 3), offsets_us=(0,) * 4, counts=b.counts(),
                gain_idx=(0,) * 4, flags=(1, 0, 0, 0))
    (e,) = p.feed(encode_frame(s, b.seq), 0)
    assert e.flags & EstimateFlag.SATURATED and e.n_used == 3


def test_samples_before_info_are_counted_not_estimated() -> None:
    cfg = psn4()
    b = FakeBoard(cfg)
    p = Pipeline(cfg)
    assert p.feed(b.samples(5), 0) == []
    assert p.counters.samples_before_info == 5
    assert len(p.feed(b.info_frame() + b.samples(5), 0)) == 5


def test_info_mismatch_names_both_sides() -> None:
    cfg = psn4()
    with pytest.raises(HandshakeError, match=r"4 sensors.*reports 2 channels"):
        Pipeline(cfg, make_info(n_channels=2))
    board = dataclasses.replace(BoardConfig(), gains=(1.0, 10.0))
    cfg2 = dataclasses.replace(cfg, sections={**cfg.sections, "board": board})
    with pytest.raises(HandshakeError, match=r"expects gains \[1.0, 10.0\].*reports \[1.0, 2.0"):
        Pipeline(cfg2, make_info())


def test_channel_mapping_reorders_and_is_checked() -> None:
    cfg = psn4()
    board = BoardConfig(channels=(("s1", 3), ("s2", 2), ("s3", 1), ("s4", 0)))
    cfg2 = dataclasses.replace(cfg, sections={**cfg.sections, "board": board})
    sink = Collect(detail=True)
    p = Pipeline(cfg2, make_info(), sinks=[sink])
    assert p.estimator.converter is not None and p.estimator.converter.channels == (3, 2, 1, 0)
    # Counts, gains and signals reach the sinks in sensor order; a channel absent from the
    # sweep is a zero count and a NaN signal.
    full = Samples(t_us=1000, channels=(0, 1, 2, 3), offsets_us=(0, 1, 2, 3),
                   counts=(100, 200, 300, 400), gain_idx=(0, 1, 0, 1), flags=(0, 0, 0, 0))
    part = Samples(t_us=2000, channels=(0, 2), offsets_us=(0, 1), counts=(11, 33),
                   gain_idx=(1, 0), flags=(0, 0))
    p.feed(encode_frame(full, 0) + encode_frame(part, 1), 0)
    d0, d1 = sink.details
    assert tuple(d0.counts) == (400, 300, 200, 100) and tuple(d0.gain_idx) == (1, 0, 1, 0)
    assert tuple(d1.counts) == (0, 33, 0, 11) and tuple(d1.gain_idx) == (0, 0, 0, 1)
    assert np.isnan(d1.signal[0]) and np.isnan(d1.signal[2]) and d1.signal[3] > 0
    bad = BoardConfig(channels=(("s1", 0), ("nope", 1)))
    with pytest.raises(ConfigError, match=r"board\.channels"):
        Pipeline(dataclasses.replace(cfg, sections={"board": bad}))


def test_protocol_version_mismatch_is_a_handshake_error() -> None:
    cfg = psn4()
    p = Pipeline(cfg)
    with pytest.raises(HandshakeError, match="version"):
        p.feed(encode_frame(make_info(protocol_version=2), 0, version=2), 0)
    # A run of VERSION_RUN well-formed foreign frames is a fact as well.
    run = b"".join(encode_frame(Ping(k), k, version=2) for k in range(VERSION_RUN))
    with pytest.raises(HandshakeError, match="version 2"):
        Pipeline(cfg).feed(run, 0)
    with pytest.raises(HandshakeError, match=r"host speaks protocol version 1.*reports version 3"):
        Pipeline(cfg).feed(encode_frame(make_info(protocol_version=3), 0), 0)


def test_a_diverged_filter_is_lost_counted_and_reacquired() -> None:
    cfg = psn4()
    b = FakeBoard(cfg)
    sink = Collect()
    p = Pipeline(cfg, sinks=[sink])
    p.feed(b.info_frame() + b.samples(100), 0)
    trk = p.estimator.sup.track
    assert trk is not None and p.estimator.sup.state == TrackState.TRACKING
    real = trk.ekf.step_into

    def poisoned(t, y, out):  # type: ignore[no-untyped-def]
        real(t, y, out)
        trk.ekf.scale_covariance((1.0, math.nan, 1.0, 1.0, 1.0))   # the filter's own P
        return out

    trk.ekf.step_into = poisoned  # type: ignore[method-assign]
    (e,) = p.feed(b.samples(1), 0)
    assert e.track == TrackState.LOST
    # the last lock is the step's own finite output, or NaN: never a state with a NaN in it
    assert np.isfinite(e.x).all() == np.isfinite(e.P).all()
    assert p.counters.diverged == 1
    assert any(lv == "ERROR" and "diverged" in t for lv, t in sink.events)
    ests = p.feed(b.samples(200), 0)
    assert ests[0].flags & EstimateFlag.REINIT and ests[-1].track == TrackState.TRACKING
    assert p.counters.reacquisitions == 1


def test_a_track_knocked_out_of_the_model_is_lost_and_reacquired() -> None:
    """Knocked out of the model's domain (no sensor usable), the track is LOST within
    ``lost_after`` samples with a WARN event, published frozen; the object still seen, the
    next sample starts an acquisition (REINIT, counted) that finds it again."""
    cfg = psn4()
    b = FakeBoard(cfg)
    sink = Collect()
    p = Pipeline(cfg, sinks=[sink])
    p.feed(b.info_frame() + b.samples(300), 0)
    sup = p.estimator.sup
    n = sup.scfg.lost_after
    trk = sup.track
    assert trk is not None and p.counters.reinits == 1
    t = trk.ekf.t
    trk.ekf.reset(x0=np.array([200.0, 0.0, 80.0, 0.0, 1.0]), P0=trk.ekf.P)  # every |u| >= r
    trk.ekf.t = t
    ests = p.feed(b.samples(n + 300), 0)
    assert all(e.flags & EstimateFlag.NO_UPDATE for e in ests[:n])
    assert ests[n - 1].track == TrackState.LOST
    assert ests[n].flags & EstimateFlag.REINIT and ests[n].track == TrackState.ACQUIRING
    assert p.counters.reacquisitions == 1 and p.counters.reinits == 2
    x = ests[-1].x
    assert abs(x[0] - X_TRUE[0]) < 0.5 and abs(x[2] - X_TRUE[2]) < 0.5 and ests[-1].n_used == 4
    assert ests[-1].track == TrackState.TRACKING
    warns = [t for lv, t in sink.events if lv == "WARN"]
    assert len(warns) == 1 and "TRACKING -> LOST" in warns[0]


def test_line_noise_of_another_version_does_not_stop_the_pipeline() -> None:
    """Three noise bytes glued to a frame pass the CRC as version 210: noise, not a mismatch."""
    cfg = psn4()
    b = FakeBoard(cfg)
    p = Pipeline(cfg)
    p.feed(b.info_frame() + b.samples(3), 0)
    ests = p.feed(bytes.fromhex("03d28e") + b.frame(Ping(0xDEADBEEF)) + b.samples(3), 0)
    assert len(ests) == 3 and not any(e.flags & EstimateFlag.SEQ_GAP for e in ests)
    assert p.decoder_stats()["version_mismatches"] == 1


def test_duplicates_and_replayed_frames_never_reach_the_filter() -> None:
    cfg = psn4()
    b = FakeBoard(cfg, seq=100)
    sink = Collect()
    p = Pipeline(cfg, sinks=[sink])
    p.feed(b.info_frame(), 0)
    frames = [b.samples(1) for _ in range(6)]          # seq 101..106
    stream = [*frames[:3], frames[2], frames[3], frames[1], *frames[4:]]
    ests = p.feed(b"".join(stream), 0)
    assert [e.seq for e in ests] == [101, 102, 103, 104, 105, 106]   # each measurement once
    assert p.counters.reinits == 1 and p.counters.reboots == 0     # only the INFO's
    assert not any(e.flags & EstimateFlag.SEQ_GAP for e in ests)
    st = p.decoder_stats()
    assert (st["duplicates"], st["seq_resets"], st["seq_gaps"], st["lost_frames"]) == (2, 0, 0, 0)
    # The filter stepped once per measurement: the same as a clean stream.
    ref = Pipeline(cfg)
    b2 = FakeBoard(cfg, seq=100)
    clean = ref.feed(b2.info_frame() + b2.samples(6), 0)
    assert all(_same(a, c) for a, c in zip(ests, clean, strict=True))


def test_an_older_frame_with_other_bytes_is_out_of_order_not_a_reboot() -> None:
    cfg = psn4()
    b = FakeBoard(cfg, seq=100)
    p = Pipeline(cfg)
    p.feed(b.info_frame() + b.samples(3), 0)          # seq 101..103
    old = FakeBoard(cfg, seq=101, t_us=b.t_us - 2000).samples(1)   # a seq-101 frame, other time
    ests = p.feed(old + b.samples(2), 0)
    assert [e.seq for e in ests] == [104, 105]
    assert p.counters.reboots == 0 and p.counters.reinits == 1
    assert p.decoder_stats()["out_of_order"] == 1


def test_the_pipeline_splits_on_delimiters_once_and_records_every_byte() -> None:
    """The raw pieces the sinks get partition the input, overlong runs included, and feeding
    them back gives the same estimates."""
    cfg = psn4()
    b = FakeBoard(cfg)
    sink = Collect()
    p = Pipeline(cfg, sinks=[sink])
    data = b.info_frame() + b.samples(5) + bytes(range(1, 256)) * 3 + b.samples(5)
    ests = []
    for i in range(0, len(data), 97):
        ests += p.feed(data[i:i + 97], 0)
    assert b"".join(sink.raw) == data
    again = Pipeline(cfg)
    replayed = [e for w in sink.raw for e in again.feed(w, 0)]
    assert [e.seq for e in replayed] == [e.seq for e in ests] and len(ests) == 10
    assert p.decoder_stats()["oversize"] == 1


def test_a_reload_takes_the_supervisor_thresholds_and_keeps_the_track() -> None:
    cfg = psn4()
    b = FakeBoard(cfg)
    p = Pipeline(cfg)
    p.feed(b.info_frame() + b.samples(300), 0)
    assert p.estimator.sup.state == TrackState.TRACKING
    new = dataclasses.replace(cfg.sections["supervisor"], track_range_mm=100.0, lost_after=20)
    p.set_filter_config(dataclasses.replace(cfg, sections={**cfg.sections, "supervisor": new}))
    assert p.estimator.sup.scfg.track_range_mm == 100.0 and p.estimator.sup.scfg.lost_after == 20
    ests = p.feed(b.samples(50), 0)
    assert all(e.track == TrackState.TRACKING for e in ests)
    assert not any(e.flags & EstimateFlag.REINIT for e in ests)


def test_board_replies_reach_the_handshake_log_and_events(caplog: pytest.LogCaptureFixture) -> None:
    """ACK and NACK wait for the handshake in arrival order after the INFO; a NACK is counted
    and a WARN event, a LOG goes to the board's logger at its level, the last STATUS is kept;
    none of them touches the estimates."""
    cfg = psn4()
    b = FakeBoard(cfg)
    sink = Collect()
    p = Pipeline(cfg, sinks=[sink])
    st = Status(uptime_us=5, overruns=0, dropped_tx=0, rx_errors=0, state=BoardState.STREAMING,
                rate_hz=1000, channel_mask=0xF)
    nack = Nack(0x81, 7, ErrorCode.BAD_ARGUMENT, 3)
    with caplog.at_level(logging.DEBUG, logger="psn_daemon.board"):
        ests = p.feed(b.info_frame() + b.frame(Ack(0x81, 6)) + b.samples(3) + b.frame(nack)
                      + b.frame(Log(30, "hot")) + b.frame(Log(33, "odd")) + b.frame(st)
                      + b.samples(2), 0)
    assert len(ests) == 5 and p.last_status == st
    assert [type(r) for r in p.replies] == [type(b.info), Ack, Nack] and p.replies[2] == nack
    assert p.counters.nacks == 1 and p.counters.board_logs == 2
    assert [t for lv, t in sink.events if lv == "WARN"] == [
        "board refused command 0x81 (seq 7): BAD_ARGUMENT, detail 3"]
    board = [(r.levelno, r.getMessage()) for r in caplog.records if r.name == "psn_daemon.board"]
    assert board == [(logging.WARNING, "board: hot"), (logging.INFO, "board: odd")]


def test_pipeline_stays_framing_board_clock_and_dispatch() -> None:
    """pipeline.py is framing, the board clock and dispatch: at most 200 lines, no function over
    60. Conversion, the supervisor's bookkeeping and the step detail (estimator), the board's
    clock (board_clock), its replies (board_replies) and the counters live in their modules."""
    import psn_daemon.daemon.pipeline as mod

    src = Path(mod.__file__).read_text(encoding="utf-8")
    assert len(src.splitlines()) <= 200
    long = {n.name: n.end_lineno - n.lineno + 1 for n in ast.walk(ast.parse(src))
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))
            and n.end_lineno is not None and n.end_lineno - n.lineno + 1 > 60}
    assert not long
