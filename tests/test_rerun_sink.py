"""The rerun sink, fed directly with known estimates: what lands in the .rrd, late viewers,
bad settings. The daemon-level tests (sim board, SIGTERM) are in test_rerun_daemon.py."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from firmware_protocol import SimTruth, encode_frame
from psn_daemon.config.loader import load_config, loads_config
from psn_daemon.config.rerun import RerunConfig, add_rerun_arguments, logger_cpu_set, settings_from
from psn_daemon.config.types import STATE_NAMES, PsnConfig
from psn_daemon.errors import ConfigError
from psn_daemon.estimation.ekf import GATED, OUT_OF_MODEL, USED
from psn_daemon.messages import Estimate, EstimateFlag, Health, TrackState
from psn_daemon.model.measurement import SensorArray, measure
from psn_daemon.sinks import rerun_sink
from psn_daemon.sinks.base import Sink, StepDetail
from psn_daemon.sinks.rerun_sink import RerunSink
from psn_daemon.viz import geometry, style, viewer
from psn_daemon.viz.rrd_read import n_blueprints, read_rrd

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config" / "psn4.yaml"
T0_US = 3_000_000_007          # a board clock well past a u32 wrap, odd to catch rounding


@pytest.fixture(autouse=True)
def _strict() -> None:
    rr.set_strict_mode(True)


@pytest.fixture(scope="module")
def cfg() -> PsnConfig:
    return load_config(CONFIG)


def make_run(cfg: PsnConfig, n: int, seed: int = 1):
    """n estimates at 1 kHz with details, plus truth, around a cylinder moving in G."""
    arr = SensorArray.from_config(cfg)
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        t = k * 1e-3
        xt = np.array([6 * np.sin(3 * t), 18 * np.cos(3 * t), 85 + 20 * np.sin(2 * t),
                       40 * np.cos(2 * t), 1.0])
        x = xt + rng.normal(0, [0.3, 3, 0.5, 3, 0.01])
        A = rng.normal(size=(5, 5))
        P = A @ A.T * 0.1 + np.eye(5)
        m = measure(x, arr)
        y = measure(xt, arr).h + rng.normal(0, 1, arr.m)
        gain = np.full(arr.m, 1 if k < n // 2 else 2, dtype=np.int64)   # one gain switch per sensor
        gated = np.zeros(arr.m, bool)
        if k == n // 3:
            gated[1] = True
        track = (TrackState.NO_OBJECT if k < 10 else TrackState.ACQUIRING if k < 50
                 else TrackState.TRACKING)
        est = Estimate(seq=k, t_board_us=T0_US + 1000 * k, t_host_ns=k, x=x, P=P,
                       nis=float(rng.chisquare(4)), n_used=4 - int(gated.sum()), health=Health.OK,
                       flags=EstimateFlag.REINIT if k == 0 else EstimateFlag.NONE, track=track,
                       track_age_s=1e-3 * (k if k < 10 else k - 10 if k < 50 else k - 50))
        status = np.where(gated, GATED, np.where(m.valid, USED, OUT_OF_MODEL))
        det = StepDetail(counts=(y * 40).astype(np.int64).tolist(), gain_idx=gain.tolist(),
                         signal=y.tolist(), h_pred=m.h.tolist(), innovation=(y - m.h).tolist(),
                         status=status.tolist(), loop_us=float(20 + k % 7))
        out.append((est, det, xt))
    return out


def feed(sink: RerunSink, run) -> None:
    """As the pipeline calls the hooks: the detail to a sink that asks for it, the truth as its
    SIM_TRUTH wire frame (the live sink takes it from there) and, to a sink that asks, as an
    array."""
    for est, det, xt in run:
        sink.on_estimate(est, det if sink.wants_detail else None)
        sink.on_raw(encode_frame(SimTruth(est.t_board_us % 2**32, *map(float, xt)), est.seq), 0)
        if sink.wants_truth:
            sink.on_truth(est.t_board_us, xt)


def test_file_holds_every_estimate_exactly(tmp_path: Path, cfg: PsnConfig) -> None:
    """What the writer makes of known estimates, details and truth (fed as a replay feeds
    them; the live path's detail, rebuilt from the wire, is checked against the loop's own in
    test_live_detail_is_rebuilt_from_the_wire_exactly)."""
    path = tmp_path / "run.rrd"
    run = make_run(cfg, 600)
    sink = RerunSink.offline(path, cfg)
    sink.on_event(None, "INFO", "connected to /dev/pts/3")     # before any board time
    feed(sink, run[:300])
    sink.on_event(None, "WARN", "board re-handshake")
    feed(sink, run[300:])
    sink.close()
    sink.close()                                                # idempotent

    d = read_rrd(path)
    t_ns = np.array([e.t_board_us for e, _, _ in run], dtype=np.int64) * 1000
    X = np.stack([e.x for e, _, _ in run])
    P = np.stack([e.P for e, _, _ in run])
    for j, name in enumerate(STATE_NAMES):
        rows = d[style.state_path(name)]
        np.testing.assert_array_equal(rows["t"], t_ns)
        v = np.array(rows["Scalars:scalars"])
        np.testing.assert_array_equal(v[:, 0], X[:, j])                      # same values, bit for bit
        np.testing.assert_allclose(v[:, 1] - v[:, 0], 2 * np.sqrt(P[:, j, j]), rtol=1e-12)
        truth = d[style.truth_path(name)]                         # at 200 Hz: every 5th
        np.testing.assert_array_equal(truth["t"], t_ns[::5])
        np.testing.assert_array_equal(np.array(truth["Scalars:scalars"])[:, 0],
                                      np.stack([xt for _, _, xt in run])[::5, j])
    nis = np.array(d[style.NIS]["Scalars:scalars"])
    np.testing.assert_array_equal(nis[:, 0], [e.nis for e, _, _ in run])
    assert np.isclose(nis[0, 1], 9.4877, atol=1e-3)              # chi2 95 % with 4 dof
    np.testing.assert_allclose(np.array(d[style.TRACE_P]["Scalars:scalars"])[:, 0],
                               np.trace(P, axis1=1, axis2=2))
    np.testing.assert_array_equal(d[style.TRACK]["t"], t_ns)                  # the track state
    np.testing.assert_array_equal(np.array(d[style.TRACK]["Scalars:scalars"])[:, 0],
                                  [int(e.track) for e, _, _ in run])
    sig = np.array(d[style.sensor_path("s2")]["Scalars:scalars"])
    np.testing.assert_array_equal(sig[:, 0], [det.signal[1] for _, det, _ in run])
    np.testing.assert_array_equal(sig[:, 1], [det.h_pred[1] for _, det, _ in run])
    assert len(d[style.COUNTS]["t"]) == len(d[style.GAIN]["t"]) == len(d[style.LOOP_US]["t"]) == 600

    # Entity paths and the blueprint.
    expected = {style.EST, style.EST_COV, style.EST_TRAIL, style.TRUTH, style.SENSOR_HITS,
                style.INNOVATION, style.EVENTS, style.HEALTH, style.N_USED,
                style.EST_OUTLINE + "#static", style.EST_CENTRE + "#static", style.EST_COV + "#static",
                style.TRUTH_OUTLINE + "#static", style.SENSORS + "#static", style.SENSOR_LOS + "#static",
                style.PALM + "#static", style.FRAME_G + "#static"}
    assert expected <= set(d), expected - set(d)
    assert n_blueprints(path) == 1
    # The gripper view: ~30 Hz redraws; the outline (radius r) is placed at the estimate.
    place = d[style.EST]
    assert 15 <= len(place["t"]) <= 20
    i = int(np.searchsorted(t_ns, place["t"][-1]))
    np.testing.assert_allclose(place["Transform3D:translation"][-1][0], [X[i, 0], X[i, 2], 0.0], rtol=1e-6)
    outline = np.array(d[style.EST_OUTLINE + "#static"]["LineStrips2D:strips"][0][0])
    np.testing.assert_allclose(np.hypot(outline[:, 0], outline[:, 1]), cfg.object.radius, rtol=1e-6)
    # The 2σ ellipse: the unit circle under L with L Lᵀ = 4 P₂ (rotated with P's eigenvectors).
    cov = d[style.EST_COV]
    i = int(np.searchsorted(t_ns, cov["t"][-1]))
    M = np.array(cov["Transform3D:mat3x3"][-1][0]).reshape(3, 3).T     # stored column-major
    P2 = P[i][np.ix_([0, 2], [0, 2])]
    np.testing.assert_allclose(M[:2, :2] @ M[:2, :2].T, 4 * P2, rtol=1e-5, atol=1e-6)
    unit = np.array(d[style.EST_COV + "#static"]["LineStrips2D:strips"][0][0])
    np.testing.assert_allclose(np.hypot(unit[:, 0], unit[:, 1]), 1.0, rtol=1e-6)

    # Events: the untimed ones take the board time around them; derived gain switches and gating.
    ev = d[style.EVENTS]
    texts = [r[0] for r in ev["TextLog:text"]]
    times = dict(zip(texts, ev["t"], strict=True))
    assert times["connected to /dev/pts/3"] == t_ns[0]
    assert t_ns[0] < times["board re-handshake"] <= t_ns[-1]
    assert sum("gain switch" in t for t in texts) == 1       # all four at once: one line
    assert "gain switch s1 1 → 2, s2 1 → 2, s3 1 → 2, s4 1 → 2" in texts
    assert times["s2 gated out (Mahalanobis gate)"] == t_ns[200]
    assert [r[0] for r in ev["TextLog:level"]][texts.index("board re-handshake")] == "WARN"


def test_steps_without_detail_keep_every_estimate(tmp_path: Path, cfg: PsnConfig) -> None:
    """At the default detail rate most steps come without a StepDetail (None): every estimate
    is still in the file, the per-sensor plots and the loop time only at the steps with one,
    with their values."""
    path = tmp_path / "sparse.rrd"
    run = make_run(cfg, 400)
    with_detail = [k % 5 == 0 or k == 133 for k in range(len(run))]
    sink = RerunSink.offline(path, cfg)
    for (est, det, xt), keep in zip(run, with_detail, strict=True):
        sink.on_estimate(est, det if keep else None)
        sink.on_truth(est.t_board_us, xt)
    sink.close()
    d = read_rrd(path)
    t_ns = np.array([e.t_board_us for e, _, _ in run], dtype=np.int64) * 1000
    np.testing.assert_array_equal(d[style.state_path("q2")]["t"], t_ns)
    np.testing.assert_array_equal(np.array(d[style.state_path("q2")]["Scalars:scalars"])[:, 0],
                                  [e.x[2] for e, _, _ in run])
    kept = [det for (_, det, _), keep in zip(run, with_detail, strict=True) if keep]
    for path_ in (style.sensor_path("s3"), style.COUNTS, style.INNOVATION, style.LOOP_US):
        np.testing.assert_array_equal(d[path_]["t"], t_ns[with_detail])
    np.testing.assert_array_equal(np.array(d[style.sensor_path("s3")]["Scalars:scalars"])[:, 0],
                                  [det.signal[2] for det in kept])
    np.testing.assert_array_equal(np.array(d[style.LOOP_US]["Scalars:scalars"])[:, 0],
                                  [det.loop_us for det in kept])


def _sim_wire(cfg: PsnConfig, scenario: Path, seconds: float, rate_hz: int = 1000) -> list[bytes]:
    """The simulated board's wire segments (INFO, ACKs, SAMPLES, SIM_TRUTH, STATUS) for
    ``seconds`` of a scenario, produced without real-time pacing."""
    from firmware_protocol import GetInfo, Start
    from psn_daemon.sim.board import SimBoard

    fw = SimBoard(scenario, cfg, fast=True).firmware
    fw.receive(encode_frame(GetInfo(), 1) + encode_frame(Start(rate_hz, 0xF), 2), 0.0)
    t = 0.0
    while t < seconds:
        t += 0.25
        fw.produce(t, max_sweeps=2000)
    data = bytes(fw.tx)
    return [seg + b"\x00" for seg in data.split(b"\x00") if seg]


def test_live_detail_is_rebuilt_from_the_wire_exactly(tmp_path: Path, cfg: PsnConfig) -> None:
    """Live, the loop hands the rerun sink only the raw frames and the datagrams; the logger
    process rebuilds each step's per-sensor detail and the truth. What a user relies on: the
    plots show exactly what the loop's own filter saw (signal, h(x) at the prior, innovation,
    counts, gains: equal, bit for bit, to the StepDetail the loop builds for a sink that asks),
    at the detail rate plus every notable step, also after a reloaded tuning (SIGHUP); truth
    as the board sent it."""
    from psn_daemon.daemon.pipeline import Pipeline
    from psn_daemon.sinks.base import DetailSchedule

    class Capture(Sink):
        wants_detail = True          # detail_rate_hz None: every step

        def __init__(self) -> None:
            self.rows: list = []
            self.truth: list = []

        def on_estimate(self, est, detail=None) -> None:  # type: ignore[no-untyped-def]
            self.rows.append((est, detail))

        def on_truth(self, t_board_us, x_true) -> None:  # type: ignore[no-untyped-def]
            self.truth.append((t_board_us, x_true.copy()))

    path = tmp_path / "live.rrd"
    wire = _sim_wire(cfg, ROOT / "config" / "scenarios" / "paper_4_3_sinusoid.yaml", 3.0)
    cap = Capture()
    sink = RerunSink(RerunConfig(rrd=str(path)), cfg, announce=lambda s: None)
    assert not sink.wants_detail and not sink.wants_truth     # the loop builds neither for it
    pipe = Pipeline(cfg, sinks=[cap, sink])
    tuned = dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, gate_mahalanobis2=3.0))
    half = len(wire) // 2
    for k, w in enumerate(wire):
        if k == half:                # as the runner applies SIGHUP, between two reads
            pipe.set_filter_config(tuned)
            sink.on_reconfig(time.monotonic_ns(), tuned)
        pipe.feed(w, time.monotonic_ns())
    sink.close()
    assert len(cap.rows) > 2500

    d = read_rrd(path)
    t_ns = np.array([e.t_board_us for e, _ in cap.rows], dtype=np.int64) * 1000
    np.testing.assert_array_equal(d[style.state_path("q1")]["t"], t_ns)
    # The track state, from the datagrams, and its transitions in the event log.
    tracks = [int(e.track) for e, _ in cap.rows]
    np.testing.assert_array_equal(np.array(d[style.TRACK]["Scalars:scalars"])[:, 0], tracks)
    assert tracks[-1] == TrackState.TRACKING
    texts = [r[0] for r in d[style.EVENTS]["TextLog:text"]]
    changes = [t for t in texts if t.startswith("track ")]
    assert any(t.startswith("track ACQUIRING -> TRACKING: ") for t in changes), texts
    assert len(changes) >= int(np.count_nonzero(np.diff(tracks)))
    sched = DetailSchedule(RerunConfig().detail_rate_hz)
    due = np.array([sched.due(e.t_board_us, int(e.flags), det.gain_idx) for e, det in cap.rows])
    assert 0.2 < due.mean() < 0.5                              # 200 Hz plus the notable steps
    det = [x for (_, x), keep in zip(cap.rows, due, strict=True) if keep]
    np.testing.assert_array_equal(d[style.COUNTS]["t"], t_ns[due])   # none left unverified
    for i, name in enumerate(cfg.sensor_names):
        v = np.array(d[style.sensor_path(name)]["Scalars:scalars"])
        np.testing.assert_array_equal(v[:, 0], [x.signal[i] for x in det])
        np.testing.assert_array_equal(v[:, 1], [x.h_pred[i] for x in det])
    np.testing.assert_array_equal(np.array(d[style.INNOVATION]["Scalars:scalars"]),
                                  [x.innovation for x in det])
    np.testing.assert_array_equal(np.array(d[style.COUNTS]["Scalars:scalars"]), [x.counts for x in det])
    np.testing.assert_array_equal(np.array(d[style.GAIN]["Scalars:scalars"]), [x.gain_idx for x in det])
    gated = sum(x.status.count(GATED) for x in det[len(det) // 2:])
    assert gated > 0, "the tighter gate after the reload should gate some sensors"
    lat = np.array(d[style.LOOP_US]["Scalars:scalars"])[1:, 0]
    assert np.all(np.isfinite(lat)) and np.all(lat > 0)       # receive → estimate out, µs
    # Truth: what the board sent, at the writer's rate (first of each 5 ms).
    tt = np.array([t for t, _ in cap.truth])
    first = np.r_[True, tt[1:] // 5000 != tt[:-1] // 5000]
    truth = d[style.truth_path("q2")]
    np.testing.assert_array_equal(truth["t"], tt[first] * 1000)
    np.testing.assert_array_equal(np.array(truth["Scalars:scalars"])[:, 0],
                                  [x[2] for (_, x), f in zip(cap.truth, first, strict=True) if f])


def test_rows_handed_over_in_blocks_lose_no_tail_and_an_event_flushes_them(tmp_path: Path,
                                                                           cfg: PsnConfig) -> None:
    """The loop hands its rows to the logger ROWS_PER_PUT at a time. What a user relies on:
    the last estimates before a disconnect reach the logger with the disconnect's event (not
    only at the next connection), and a run whose length is no multiple of the block still has
    every estimate and truth row in the file."""
    path = tmp_path / "tail.rrd"
    n = 3 * rerun_sink.ROWS_PER_PUT + 5
    run = make_run(cfg, n)
    sink = RerunSink(RerunConfig(rrd=str(path)), cfg, announce=lambda s: None)
    feed(sink, run[:-3])
    ring = sink._ring
    before = ring._head
    assert before > 0 and sink._nrows > 0
    sink.on_event(None, "WARN", "disconnected: port lost")    # the loop thread's event
    assert ring._head > before and sink._nrows == 0            # the pending rows went too
    feed(sink, run[-3:])                                       # and 3 more, left for close
    sink.close()
    d = read_rrd(path)
    t_ns = np.array([e.t_board_us for e, _, _ in run], dtype=np.int64) * 1000
    np.testing.assert_array_equal(d[style.state_path("q1")]["t"], t_ns)
    np.testing.assert_array_equal(d[style.truth_path("q1")]["t"], t_ns[::5])
    assert "disconnected: port lost" in [r[0] for r in d[style.EVENTS]["TextLog:text"]]


def test_raw_frames_without_estimates_do_not_pile_up_in_the_loop(tmp_path: Path,
                                                                  cfg: PsnConfig) -> None:
    """A board that sends only line noise (or STATUS) gives the loop raw segments and no
    estimate: they go on to the logger once a few KiB wait, so the loop's buffer stays bounded,
    and the file still opens with the estimates that come afterwards."""
    path = tmp_path / "noise.rrd"
    sink = RerunSink(RerunConfig(rrd=str(path)), cfg, announce=lambda s: None)
    noise = bytes(range(1, 200)) + b"\x00"
    for _ in range(5000):                                       # ~1 MB of garbage segments
        sink.on_raw(noise, 0)
        assert len(sink._rows) < rerun_sink.MAX_PENDING_BYTES
    run = make_run(cfg, 20)
    feed(sink, run)
    sink.close()
    assert sink.dropped == 0
    d = read_rrd(path)
    np.testing.assert_array_equal(d[style.state_path("q1")]["t"],
                                  [e.t_board_us * 1000 for e, _, _ in run])


def test_rows_forward_the_stream_sinks_datagram(tmp_path: Path, cfg: PsnConfig, monkeypatch) -> None:
    """With the controller stream in front (as build_sinks links them), each row carries the
    datagram the controller got, packed once; the file holds the same values as the stream."""
    from psn_daemon.client import EstimateClient
    from psn_daemon.config.stream import Destination
    from psn_daemon.sinks import registry
    from psn_daemon.sinks.udp_stream import UdpStreamSink

    with EstimateClient(port=0) as client:
        stream = UdpStreamSink((Destination("127.0.0.1", client.port),))
        sink = RerunSink(RerunConfig(rrd=str(tmp_path / "w.rrd")), cfg, announce=lambda s: None)
        sink.wire_source = stream
        packed = []
        orig = sink._packer.pack
        sink._packer.pack = lambda est, t: packed.append(est) or orig(est, t)  # type: ignore[method-assign]
        run = make_run(cfg, 300)
        for est, _, _ in run:
            stream.on_estimate(est)
            sink.on_estimate(est)
        extra = dataclasses.replace(run[-1][0], seq=999, t_board_us=run[-1][0].t_board_us + 1000)
        sink.on_estimate(extra, None)              # not the one the stream sent: packed here
        sink.close()
        got = list(client.iter(timeout_s=0.5))
        stream.close()
    assert [e.seq for e in packed] == [999]
    d = read_rrd(tmp_path / "w.rrd")
    q2 = np.array(d[style.state_path("q2")]["Scalars:scalars"])[:, 0]
    np.testing.assert_array_equal(q2[:300], [e.x[2] for e in got])
    np.testing.assert_array_equal(d[style.state_path("q2")]["t"][:300],
                                  [e.t_board_us * 1000 for e in got])
    # build_sinks links a forwarding sink to the stream sink before it.
    class Fwd(Sink):
        wire_source = None

    fwd = Fwd()
    table = {"stream": "x:y", "fwd": "x:z"}
    made = {"stream": stream, "fwd": fwd}
    monkeypatch.setattr(registry, "available", lambda: table)
    monkeypatch.setattr(registry, "load_factory", lambda name, target: (lambda c, a: made[name]))
    assert registry.build_sinks(None) == [stream, fwd]
    assert fwd.wire_source is stream


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _rerun_exe() -> str:
    exe = Path(sys.executable).parent / "rerun"
    return str(exe) if exe.exists() else (shutil.which("rerun") or "rerun")


def test_late_viewer_receives_history_and_live_data(tmp_path: Path, cfg: PsnConfig) -> None:
    port = _free_port()
    run = make_run(cfg, 1000, seed=2)
    lines: list[str] = []
    sink = RerunSink(RerunConfig(serve=True, port=port, server_memory_limit="32MB"), cfg,
                     announce=lines.append)
    sink.wait_ready()
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    assert any(f"rerun --connect {url}" in s for s in lines)    # the exact command is printed
    feed(sink, run[:500])
    time.sleep(0.2)
    out = tmp_path / "dl"
    proc = subprocess.Popen([_rerun_exe(), "download", "-o", str(out), url],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 20
        f = out / "output.rrd"
        while time.monotonic() < deadline and (not f.exists() or f.stat().st_size < 50_000):
            time.sleep(0.1)
        assert f.exists(), "rerun download never wrote anything"
        feed(sink, run[500:])                                  # live, after the viewer attached
        time.sleep(1.0)
        sink.close()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.terminate()
            proc.wait(timeout=5)
    finally:
        if proc.poll() is None:
            proc.kill()
    d = read_rrd(f)
    t_ns = np.array([e.t_board_us for e, _, _ in run], dtype=np.int64) * 1000
    np.testing.assert_array_equal(d[style.state_path("q2")]["t"], t_ns)    # history + live, no gap
    np.testing.assert_array_equal(np.array(d[style.state_path("q2")]["Scalars:scalars"])[:, 0],
                                  [e.x[2] for e, _, _ in run])
    assert n_blueprints(f) == 1 and style.SENSORS + "#static" in d


def test_busy_port_falls_back_to_the_file(tmp_path: Path, cfg: PsnConfig) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        sink = RerunSink(RerunConfig(rrd=str(tmp_path / "a.rrd"), serve=True, port=port), cfg,
                         announce=lambda s: None)
        sink.wait_ready()
        assert sink.active and sink.url is None
        assert any(f"127.0.0.1:{port}" in p and "in use" in p for p in sink.problems), sink.problems
        feed(sink, make_run(cfg, 50))
        sink.close()
    assert len(read_rrd(tmp_path / "a.rrd")[style.state_path("q1")]["t"]) == 50


def test_unwritable_path_keeps_the_server(tmp_path: Path, cfg: PsnConfig) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    sink = RerunSink(RerunConfig(rrd=str(blocker / "x.rrd"), serve=True, port=0), cfg,
                     announce=lambda s: None)
    sink.wait_ready()
    assert sink.active and sink.url is not None and sink.rrd_path is None
    assert any("cannot record to" in p for p in sink.problems)
    feed(sink, make_run(cfg, 20))
    sink.close()


def test_nothing_works_means_no_output_and_no_harm(tmp_path: Path, cfg: PsnConfig, caplog) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    sink = rerun_sink.create(cfg, argparse.Namespace(rrd=str(blocker / "x.rrd")))
    assert sink is not None
    feed(sink, make_run(cfg, 30))                               # the loop can't tell
    sink.wait_ready()
    assert not sink.active and any("cannot record to" in p for p in sink.problems)
    feed(sink, make_run(cfg, 30))
    sink.close()
    assert "runs without rerun" in caplog.text
    assert rerun_sink.create(cfg, None) is None                  # not asked for: off


def test_spawn_without_display_fails_fast(tmp_path: Path, cfg: PsnConfig, monkeypatch) -> None:
    for k in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
        monkeypatch.delenv(k, raising=False)
    t0 = time.monotonic()
    with pytest.raises(viewer.ViewerUnavailableError, match="no display"):
        viewer.spawn_native_viewer("rerun+http://127.0.0.1:1/proxy")
    assert time.monotonic() - t0 < 0.5                            # checked, not tried
    t0 = time.monotonic()
    sink = RerunSink(RerunConfig(rrd=str(tmp_path / "s.rrd"), spawn_viewer=True, port=0), cfg,
                     announce=lambda s: None)
    assert time.monotonic() - t0 < 1.0                            # the loop is not held up
    feed(sink, make_run(cfg, 20))
    sink.wait_ready()
    assert sink.active and sink.url is not None                  # spawn implies the server
    assert any("no display" in p for p in sink.problems), sink.problems
    sink.close()
    assert len(read_rrd(tmp_path / "s.rrd")[style.state_path("q1")]["t"]) == 20


def test_a_stalled_logger_never_blocks_the_loop_and_drops_are_counted(tmp_path: Path,
                                                                     cfg: PsnConfig) -> None:
    """The hooks write into a non-blocking pipe: with the logger process frozen (SIGSTOP) they
    still return at once. A stall of a few seconds loses nothing (the rows wait in memory and
    are delivered when the logger resumes); a longer one drops rows beyond the backlog, counted,
    and everything not dropped reaches the file intact and in order."""
    path = tmp_path / "stalled.rrd"
    sink = RerunSink(RerunConfig(rrd=str(path)), cfg, announce=lambda s: None)
    sink.wait_ready()
    pid = sink._proc.proc.pid
    run = make_run(cfg, 500)
    worst = 0.0
    n = 0

    def feed_one() -> None:
        nonlocal worst, n
        est, _, _ = run[n % len(run)]
        est = dataclasses.replace(est, seq=n, t_board_us=T0_US + 1000 * n)
        t0 = time.perf_counter()
        sink.on_estimate(est)
        worst = max(worst, time.perf_counter() - t0)
        n += 1

    os.kill(pid, signal.SIGSTOP)
    try:
        for _ in range(8000):                 # ~8 s at 1 kHz: more than the pipe holds
            feed_one()
        assert sink._backlog_n > 1000 and sink.dropped == 0   # records waiting in memory
    finally:
        os.kill(pid, signal.SIGCONT)
    while sink._backlog and n < 200_000:      # the backlog moves on while rows keep coming
        feed_one()
        time.sleep(0.0002)
    assert not sink._backlog and sink.dropped == 0
    os.kill(pid, signal.SIGSTOP)
    try:
        while sink.dropped < 100 and n < 400_000:
            feed_one()
    finally:
        os.kill(pid, signal.SIGCONT)
    assert sink.dropped >= 100 and worst < 0.05     # never waited for the frozen logger
    sink.close()
    t = read_rrd(path)[style.state_path("q1")]["t"]
    assert len(t) == n - sink.dropped and np.all(np.diff(t) > 0)


def test_offline_sink_writes_in_the_callers_thread(tmp_path: Path, cfg: PsnConfig) -> None:
    path = tmp_path / "replay.rrd"
    before = threading.active_count()
    sink = RerunSink.offline(path, cfg)
    assert sink._proc is None and threading.active_count() == before   # no process, no thread
    feed(sink, make_run(cfg, 450))
    sink.close()
    assert len(read_rrd(path)[style.state_path("lambda")]["t"]) == 450


def test_cli_overrides_and_config_section(cfg: PsnConfig) -> None:
    p = argparse.ArgumentParser()
    add_rerun_arguments(p)
    base = RerunConfig(rrd="cfg.rrd", port=9000)
    s = settings_from(base, p.parse_args(["--rerun-serve", "--rerun-bind", "0.0.0.0"]))
    assert (s.rrd, s.serve, s.port, s.bind) == ("cfg.rrd", True, 9000, "0.0.0.0")
    s = settings_from(base, p.parse_args(["--rerun-serve", "9100", "--rrd", "x.rrd", "--web-viewer", "9191"]))
    assert (s.rrd, s.port, s.web_viewer_port, s.needs_server) == ("x.rrd", 9100, 9191, True)
    assert not settings_from(None, p.parse_args([])).active
    with pytest.raises(ValueError, match="IP address"):
        settings_from(base, p.parse_args(["--rerun-bind", "localhost:9"]))

    text = CONFIG.read_text() + "\nrerun:\n  rrd: out.rrd\n  serve: true\n  port: 9877\n"
    r = loads_config(text).sections["rerun"]
    assert (r.rrd, r.serve, r.port, r.bind) == ("out.rrd", True, 9877, "127.0.0.1")
    for bad, msg in (("  bind: everywhere\n", "IP address"), ("  server_memory_limit: lots\n", "64MB"),
                     ("  port: 70000\n", "65535"), ("  sreve: true\n", "did you mean 'serve'")):
        with pytest.raises(ConfigError, match=msg):
            loads_config(CONFIG.read_text() + "\nrerun:\n" + bad)


def test_logger_cpus_setting_pins_the_logger_off_the_loop() -> None:
    """auto: the last CPU when there are two or more; all: unpinned; a list must be usable."""
    assert logger_cpu_set("auto", {0, 1, 2, 3}) == {3}
    assert logger_cpu_set("auto", {5}) is None
    assert logger_cpu_set("all", {0, 1}) is None
    assert logger_cpu_set((0, 2), {0, 1, 2}) == {0, 2}
    with pytest.raises(ValueError, match="CPU 7 is not available"):
        logger_cpu_set((1, 7), {0, 1})
    text = CONFIG.read_text() + "\nrerun:\n  rrd: out.rrd\n"
    assert loads_config(text).sections["rerun"].logger_cpus == "auto"
    assert loads_config(text + "  logger_cpus: [1, 2]\n").sections["rerun"].logger_cpus == (1, 2)
    assert loads_config(text + "  logger_cpus: 3\n").sections["rerun"].logger_cpus == (3,)
    for bad, msg in (("  logger_cpus: some\n", "auto, all"), ("  logger_cpus: [1, 1]\n", "distinct"),
                     ("  logger_cpus: [-1]\n", "0"), ("  logger_cpus: []\n", "at least 1")):
        with pytest.raises(ConfigError, match=msg):
            loads_config(text + bad)


def test_geometry_helpers(cfg: PsnConfig) -> None:
    arr = SensorArray.from_config(cfg)
    hits, ok = geometry.los_hits(arr, np.array([0.0, 90.0]))
    assert ok.all()
    np.testing.assert_allclose(np.hypot(hits[:, 0], hits[:, 1] - 90.0), cfg.object.radius)
    seg, alpha = geometry.trail_segments(np.arange(10.0).reshape(5, 2))
    assert seg.shape == (4, 2, 2) and alpha[0] < alpha[-1]


def test_magnification_steps() -> None:
    ring = geometry.circle_strip(np.zeros(2), 1.0)
    assert geometry.magnification(ring * 5.0, 4.0) == 1
    assert geometry.magnification(ring * 0.3, 4.0) == 20
    assert geometry.magnification(ring * 0.5, 4.0) == 10
    assert geometry.magnification(ring * 0.0, 4.0) == 1


def test_web_viewer_is_served_on_loopback(cfg: PsnConfig) -> None:
    import urllib.request

    web = _free_port()
    lines: list[str] = []
    sink = RerunSink(RerunConfig(port=0, web_viewer_port=web), cfg, announce=lines.append)
    try:
        sink.wait_ready()
        assert sink.web_url is not None and sink.web_url.startswith(f"http://127.0.0.1:{web}/?url=")
        assert any(f"web viewer at {sink.web_url}" in s for s in lines)
        body = b""
        end = time.monotonic() + 20
        while time.monotonic() < end and not body:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=2) as r:
                    body = r.read()
            except OSError:
                time.sleep(0.2)
        assert b"<html" in body.lower() or b"<!doctype" in body.lower()
        with socket.socket() as s:                                   # loopback only
            s.settimeout(1)
            other = [a for a in socket.gethostbyname_ex(socket.gethostname())[2] if not a.startswith("127.")]
            if other:
                assert s.connect_ex((other[0], web)) != 0
    finally:
        sink.close()
    with socket.socket() as s:                                       # stopped with the sink
        assert s.connect_ex(("127.0.0.1", web)) != 0


def test_busy_web_port_keeps_the_rest(tmp_path: Path, cfg: PsnConfig) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        sink = RerunSink(RerunConfig(rrd=str(tmp_path / "w.rrd"), port=0,
                                     web_viewer_port=busy.getsockname()[1]), cfg, announce=lambda s: None)
        sink.wait_ready()
        assert sink.url is not None and sink.web_url is None
        assert any("web viewer" in p for p in sink.problems)
        feed(sink, make_run(cfg, 10))
        sink.close()


def test_a_dead_logger_stops_the_sink_and_close_does_not_wait(tmp_path: Path, cfg: PsnConfig,
                                                              caplog: pytest.LogCaptureFixture) -> None:
    """The rows go into shared memory, which no system call reports as broken: the sink learns
    of a killed logger process from its reply pipe, stops packing, logs it once, and closes
    without waiting for a reader that is not there."""
    sink = RerunSink(RerunConfig(rrd=str(tmp_path / "dead.rrd")), cfg, announce=lambda s: None)
    sink.wait_ready()
    run = make_run(cfg, 200)
    feed(sink, run[:100])
    os.kill(sink._proc.proc.pid, signal.SIGKILL)
    deadline = time.monotonic() + 10
    with caplog.at_level(logging.ERROR):
        while not sink._closed and time.monotonic() < deadline:
            time.sleep(0.01)
    assert sink._closed
    assert any("logger process has gone" in r.getMessage() for r in caplog.records)
    t0 = time.perf_counter()
    feed(sink, run[100:])                      # hooks return at once, nothing is queued
    assert not sink._backlog
    sink.close()
    assert time.perf_counter() - t0 < 5.0
