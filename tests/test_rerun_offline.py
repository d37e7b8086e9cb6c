"""The rerun drawing code fed directly with known estimates (as replay feeds it, through
:class:`psn_daemon.view.offline.OfflineView`, and as the live view writes its batches, through
:class:`psn_daemon.viz.recording.Recording`): what lands in the .rrd, late viewers, bad
settings. The live path over Zenoh is in test_view_*.py."""

from __future__ import annotations

import argparse
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from psn_daemon.config.loader import load_config, loads_config
from psn_daemon.config.rerun import RerunConfig, add_rerun_arguments, settings_from
from psn_daemon.config.types import STATE_NAMES, PsnConfig
from psn_daemon.errors import ConfigError
from psn_daemon.estimation.ekf import GATED, OUT_OF_MODEL, USED
from psn_daemon.messages import Estimate, EstimateFlag, Health, TrackState
from psn_daemon.model.measurement import SensorArray, measure
from psn_daemon.sinks.base import StepDetail
from psn_daemon.view.offline import OfflineView, device_name
from psn_daemon.viz import geometry, style, viewer
from psn_daemon.viz.batch import Batch, DetailColumns, EstimateColumns
from psn_daemon.viz.recording import Recording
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


def ent(cfg: PsnConfig, path: str) -> str:
    """``path`` under the config's device subtree."""
    return style.device_prefix(device_name(cfg)) + path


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
                       track_age_s=1e-3 * (k if k < 10 else k - 10 if k < 50 else k - 50), index=k)
        status = np.where(gated, GATED, np.where(m.valid, USED, OUT_OF_MODEL))
        det = StepDetail(counts=(y * 40).astype(np.int64).tolist(), gain_idx=gain.tolist(),
                         signal=y.tolist(), h_pred=m.h.tolist(), innovation=(y - m.h).tolist(),
                         status=status.tolist(), loop_us=float(20 + k % 7))
        out.append((est, det, xt))
    return out


def feed(sink: OfflineView, run) -> None:
    """As the replay's pipeline calls the hooks."""
    for est, det, xt in run:
        sink.on_estimate(est, det)
        sink.on_truth(est.t_board_us, xt)


def recording(settings: RerunConfig, cfg: PsnConfig) -> Recording:
    return Recording(settings, devices=[(device_name(cfg), SensorArray.from_config(cfg), None)])


def write(rec: Recording, cfg: PsnConfig, run, device: str | None = None) -> None:
    """A run as the live view writes it: one batch of columns."""
    rec.write(Batch(est=EstimateColumns.from_estimates([e for e, _, _ in run]),
                    det=DetailColumns.from_details([e.t_board_us for e, _, _ in run],
                                                   [d for _, d, _ in run]),
                    truth_t_us=np.array([e.t_board_us for e, _, _ in run]),
                    truth_x=np.array([x for _, _, x in run])), device or device_name(cfg))


def test_file_holds_every_estimate_exactly(tmp_path: Path, cfg: PsnConfig) -> None:
    """What the writer makes of known estimates, details and truth (fed as a replay feeds
    them)."""
    path = tmp_path / "run.rrd"
    run = make_run(cfg, 600)
    sink = OfflineView(path, cfg)
    sink.on_event(None, "INFO", "connected to /dev/pts/3")     # before any board time
    feed(sink, run[:300])
    sink.on_event(None, "WARN", "board re-handshake")
    feed(sink, run[300:])
    sink.close()
    sink.close()                                                # idempotent

    d = read_rrd(path)
    e = lambda p: ent(cfg, p)  # noqa: E731
    t_ns = np.array([e_.t_board_us for e_, _, _ in run], dtype=np.int64) * 1000
    X = np.stack([x.x for x, _, _ in run])
    P = np.stack([x.P for x, _, _ in run])
    for j, name in enumerate(STATE_NAMES):
        rows = d[e(style.state_path(name))]
        np.testing.assert_array_equal(rows["t"], t_ns)
        v = np.array(rows["Scalars:scalars"])
        np.testing.assert_array_equal(v[:, 0], X[:, j])                      # same values, bit for bit
        np.testing.assert_allclose(v[:, 1] - v[:, 0], 2 * np.sqrt(P[:, j, j]), rtol=1e-12)
        truth = d[e(style.truth_path(name))]                      # at 200 Hz: every 5th
        np.testing.assert_array_equal(truth["t"], t_ns[::5])
        np.testing.assert_array_equal(np.array(truth["Scalars:scalars"])[:, 0],
                                      np.stack([xt for _, _, xt in run])[::5, j])
    nis = np.array(d[e(style.NIS)]["Scalars:scalars"])
    np.testing.assert_array_equal(nis[:, 0], [x.nis for x, _, _ in run])
    assert np.isclose(nis[0, 1], 9.4877, atol=1e-3)              # chi2 95 % with 4 dof
    np.testing.assert_allclose(np.array(d[e(style.TRACE_P)]["Scalars:scalars"])[:, 0],
                               np.trace(P, axis1=1, axis2=2))
    np.testing.assert_array_equal(d[e(style.TRACK)]["t"], t_ns)                  # the track state
    np.testing.assert_array_equal(np.array(d[e(style.TRACK)]["Scalars:scalars"])[:, 0],
                                  [int(x.track) for x, _, _ in run])
    sig = np.array(d[e(style.sensor_path("s2"))]["Scalars:scalars"])
    np.testing.assert_array_equal(sig[:, 0], [det.signal[1] for _, det, _ in run])
    np.testing.assert_array_equal(sig[:, 1], [det.h_pred[1] for _, det, _ in run])
    assert len(d[e(style.COUNTS)]["t"]) == len(d[e(style.GAIN)]["t"]) == len(d[e(style.LOOP_US)]["t"]) == 600

    # Entity paths and the blueprint.
    expected = {style.EST, style.EST_COV, style.EST_TRAIL, style.TRUTH, style.SENSOR_HITS,
                style.INNOVATION, style.EVENTS, style.HEALTH, style.N_USED,
                style.EST_OUTLINE + "#static", style.EST_CENTRE + "#static", style.EST_COV + "#static",
                style.TRUTH_OUTLINE + "#static", style.SENSORS + "#static", style.SENSOR_LOS + "#static",
                style.PALM + "#static", style.FRAME_G + "#static"}
    expected = {e(p) for p in expected}
    assert expected <= set(d), expected - set(d)
    assert n_blueprints(path) == 1
    # The gripper view: ~30 Hz redraws; the outline (radius r) is placed at the estimate.
    place = d[e(style.EST)]
    assert 15 <= len(place["t"]) <= 20
    i = int(np.searchsorted(t_ns, place["t"][-1]))
    np.testing.assert_allclose(place["Transform3D:translation"][-1][0], [X[i, 0], X[i, 2], 0.0], rtol=1e-6)
    outline = np.array(d[e(style.EST_OUTLINE) + "#static"]["LineStrips2D:strips"][0][0])
    np.testing.assert_allclose(np.hypot(outline[:, 0], outline[:, 1]), cfg.object.radius, rtol=1e-6)
    # The 2σ ellipse: the unit circle under L with L Lᵀ = 4 P₂ (rotated with P's eigenvectors).
    cov = d[e(style.EST_COV)]
    i = int(np.searchsorted(t_ns, cov["t"][-1]))
    M = np.array(cov["Transform3D:mat3x3"][-1][0]).reshape(3, 3).T     # stored column-major
    P2 = P[i][np.ix_([0, 2], [0, 2])]
    np.testing.assert_allclose(M[:2, :2] @ M[:2, :2].T, 4 * P2, rtol=1e-5, atol=1e-6)
    unit = np.array(d[e(style.EST_COV) + "#static"]["LineStrips2D:strips"][0][0])
    np.testing.assert_allclose(np.hypot(unit[:, 0], unit[:, 1]), 1.0, rtol=1e-6)
    # The trail: one strip per past redraw within trail_s, fading in.
    trail = d[e(style.EST_TRAIL)]
    assert len(trail["LineStrips2D:strips"][-1]) == len(place["t"]) - 1
    alpha = [c & 0xFF for c in trail["LineStrips2D:colors"][-1]]
    assert alpha == sorted(alpha) and alpha[-1] > alpha[0]

    # Events: the untimed ones take the board time around them; derived gain switches and gating.
    ev = d[e(style.EVENTS)]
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
    sink = OfflineView(path, cfg)
    for (est, det, xt), keep in zip(run, with_detail, strict=True):
        sink.on_estimate(est, det if keep else None)
        sink.on_truth(est.t_board_us, xt)
    sink.close()
    d = read_rrd(path)
    t_ns = np.array([e.t_board_us for e, _, _ in run], dtype=np.int64) * 1000
    np.testing.assert_array_equal(d[ent(cfg, style.state_path("q2"))]["t"], t_ns)
    np.testing.assert_array_equal(np.array(d[ent(cfg, style.state_path("q2"))]["Scalars:scalars"])[:, 0],
                                  [e.x[2] for e, _, _ in run])
    kept = [det for (_, det, _), keep in zip(run, with_detail, strict=True) if keep]
    for path_ in (style.sensor_path("s3"), style.COUNTS, style.INNOVATION, style.LOOP_US):
        np.testing.assert_array_equal(d[ent(cfg, path_)]["t"], t_ns[with_detail])
    np.testing.assert_array_equal(np.array(d[ent(cfg, style.sensor_path("s3"))]["Scalars:scalars"])[:, 0],
                                  [det.signal[2] for det in kept])
    np.testing.assert_array_equal(np.array(d[ent(cfg, style.LOOP_US)]["Scalars:scalars"])[:, 0],
                                  [det.loop_us for det in kept])


def test_two_devices_share_one_recording(tmp_path: Path, cfg: PsnConfig) -> None:
    """Each device under its own subtree, the blueprint with a tab per device."""
    path = tmp_path / "two.rrd"
    rec = Recording(RerunConfig(rrd=str(path)))
    arr = SensorArray.from_config(cfg)
    run = make_run(cfg, 200)
    for dev in ("left", "right"):
        rec.add_device(dev, arr)
        write(rec, cfg, run, dev)
    rec.close()
    d = read_rrd(path)
    for dev in ("left", "right"):
        np.testing.assert_array_equal(np.array(d[f"/{dev}{style.state_path('q1')}"]["Scalars:scalars"])[:, 0],
                                      [e.x[0] for e, _, _ in run])
        assert f"/{dev}{style.SENSORS}#static" in d
    assert n_blueprints(path) >= 1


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
    rec = recording(RerunConfig(serve=True, port=port, server_memory_limit="32MB"), cfg)
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    assert any(f"rerun --connect {url}" in s for s in rec.info.announce)   # the exact command
    write(rec, cfg, run[:500])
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
        write(rec, cfg, run[500:])                             # live, after the viewer attached
        time.sleep(1.0)
        rec.close()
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
    q2 = d[ent(cfg, style.state_path("q2"))]
    np.testing.assert_array_equal(q2["t"], t_ns)                       # history + live, no gap
    np.testing.assert_array_equal(np.array(q2["Scalars:scalars"])[:, 0], [e.x[2] for e, _, _ in run])
    assert n_blueprints(f) == 1 and ent(cfg, style.SENSORS) + "#static" in d


def test_busy_port_falls_back_to_the_file(tmp_path: Path, cfg: PsnConfig) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        rec = recording(RerunConfig(rrd=str(tmp_path / "a.rrd"), serve=True, port=port), cfg)
        assert rec.info.active and rec.info.url is None
        assert any(f"127.0.0.1:{port}" in p and "in use" in p for p in rec.info.problems), rec.info.problems
        write(rec, cfg, make_run(cfg, 50))
        rec.close()
    assert len(read_rrd(tmp_path / "a.rrd")[ent(cfg, style.state_path("q1"))]["t"]) == 50


def test_unwritable_path_keeps_the_server(tmp_path: Path, cfg: PsnConfig) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    rec = recording(RerunConfig(rrd=str(blocker / "x.rrd"), serve=True, port=0), cfg)
    assert rec.info.active and rec.info.url is not None and rec.info.rrd is None
    assert any("cannot record to" in p for p in rec.info.problems)
    write(rec, cfg, make_run(cfg, 20))
    rec.close()
    with pytest.raises(OSError, match="cannot write"):            # offline: a clear error
        OfflineView(blocker / "x.rrd", cfg)


def test_spawn_without_display_fails_fast(tmp_path: Path, cfg: PsnConfig, monkeypatch) -> None:
    for k in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
        monkeypatch.delenv(k, raising=False)
    t0 = time.monotonic()
    with pytest.raises(viewer.ViewerUnavailableError, match="no display"):
        viewer.spawn_native_viewer("rerun+http://127.0.0.1:1/proxy")
    assert time.monotonic() - t0 < 0.5                            # checked, not tried
    rec = recording(RerunConfig(rrd=str(tmp_path / "s.rrd"), spawn_viewer=True, port=0), cfg)
    assert rec.info.active and rec.info.url is not None          # spawn implies the server
    assert any("no display" in p for p in rec.info.problems), rec.info.problems
    write(rec, cfg, make_run(cfg, 20))
    rec.close()
    assert len(read_rrd(tmp_path / "s.rrd")[ent(cfg, style.state_path("q1"))]["t"]) == 20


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
    rec = recording(RerunConfig(port=0, web_viewer_port=web), cfg)
    try:
        url = rec.info.web_url
        assert url is not None and url.startswith(f"http://127.0.0.1:{web}/?url=")
        assert any(f"web viewer at {url}" in s for s in rec.info.announce)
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
        rec.close()
    with socket.socket() as s:                                       # stopped with the recording
        assert s.connect_ex(("127.0.0.1", web)) != 0


def test_busy_web_port_keeps_the_rest(tmp_path: Path, cfg: PsnConfig) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        rec = recording(RerunConfig(rrd=str(tmp_path / "w.rrd"), port=0,
                                    web_viewer_port=busy.getsockname()[1]), cfg)
        assert rec.info.url is not None and rec.info.web_url is None
        assert any("web viewer" in p for p in rec.info.problems)
        write(rec, cfg, make_run(cfg, 10))
        rec.close()
