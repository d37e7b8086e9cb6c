"""Replay: a recorded run reruns through the Pipeline to the same estimates, bit for bit."""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import numpy as np
import pytest
from test_daemon_fakes import FakeBoard, psn4

from psn_daemon.cli.main import main
from psn_daemon.config import load_config, loads_config
from psn_daemon.config.record import RecordConfig
from psn_daemon.daemon.pipeline import Pipeline
from psn_daemon.messages import Estimate, EstimateFlag
from psn_daemon.offline import mcap_log
from psn_daemon.offline.replay import CSV_COLUMNS, recorded_config, replay
from psn_daemon.sinks.base import Sink
from psn_daemon.sinks.recorder import McapRecorder

ROOT = Path(__file__).resolve().parent.parent


class Keep(Sink):
    def __init__(self) -> None:
        self.est: list[Estimate] = []

    def on_estimate(self, est, detail=None) -> None:  # type: ignore[no-untyped-def]
        self.est.append(est)


def live_run(tmp_path: Path, n: int = 1500, rotate_mb: float = 0, reload_at: int | None = None,
             resync_at: int | None = None) -> tuple[list[Estimate], list[Path]]:
    """A live-like run: chunked, noisy wire bytes with a corrupt frame, recorded; optionally a
    SIGHUP-style tuning reload and a reconnect (pipeline resync) at given byte offsets."""
    cfg = psn4()
    b = FakeBoard(cfg)
    rng = np.random.default_rng(7)
    wire = bytearray(b.info_frame())
    for i in range(n):
        b.x_true[0] = 3.0 + 5.0 * np.sin(i / 200)  # a moving object, so the state changes
        frame = bytearray(b.samples(1, truth=i % 10 == 0))
        if i == n // 2:
            frame[6] ^= 0x40  # a corrupt frame: a lost sample, a SEQ_GAP, garbage counted
        wire += frame
    rec = McapRecorder(RecordConfig(enabled=True, path=str(tmp_path / "live-{index:03d}.mcap"),
                                    rotate_mb=rotate_mb, chunk_kb=16, flush_s=0.01,
                                    compression="none"),
                       config_text=cfg.text, config_source=cfg.source)
    keep = Keep()
    pipe = Pipeline(cfg, sinks=[rec, keep])
    i, t = 0, 1_000_000_000
    while i < len(wire):  # bursts as a USB serial port delivers them
        k = int(rng.integers(1, 400))
        if reload_at is not None and i <= reload_at < i + k:
            new = loads_config(cfg.text.replace("accel_psd: [500.0, 500.0]", "accel_psd: [5.0, 9.0]"),
                               base_dir=ROOT / "config")
            pipe.set_filter_config(new)
            rec.on_reconfig(t, new)  # what the loop's reload tells the sinks
        if resync_at is not None and i <= resync_at < i + k:
            pipe.resync(t)  # a reconnect: partial bytes and the time origin are forgotten
            wire[i:i] = b.info_frame()  # the board sends INFO again on the new connection
        pipe.feed(bytes(wire[i:i + k]), t)
        i += k
        t += int(rng.integers(50_000, 2_000_000))
    rec.close()
    return keep.est, rec.files


def test_replay_reproduces_every_live_estimate_bit_for_bit(tmp_path: Path) -> None:
    live, files = live_run(tmp_path)
    assert len(live) >= 1490
    got: list[Estimate] = []
    s = replay(files, load_config(ROOT / "config" / "psn4.yaml"), on_estimate=got.append, verify=True)
    assert s.mismatches == 0 and s.recorded_estimates == len(live) == s.estimates
    assert [e.seq for e in got] == [e.seq for e in live]
    for a, b in zip(live, got, strict=True):
        assert a.x.tobytes() == b.x.tobytes() and a.P.tobytes() == b.P.tobytes()
        assert a.t_board_us == b.t_board_us and a.t_host_ns == b.t_host_ns and a.flags == b.flags


def test_verify_detects_a_different_estimator(tmp_path: Path) -> None:
    _, files = live_run(tmp_path, n=300)
    cfg = load_config(ROOT / "config" / "psn4.yaml")
    assert replay(files, cfg, verify=True).mismatches == 0
    q = dataclasses.replace(cfg.filter.process_noise,
                            accel_psd=tuple(2 * v for v in cfg.filter.process_noise.accel_psd))
    f2 = dataclasses.replace(cfg.filter, process_noise=q)
    s = replay(files, dataclasses.replace(cfg, filter=f2), verify=True)
    assert s.mismatches > 0 and "differs" in s.first_mismatch


def test_replay_spans_rotated_files_given_in_any_order(tmp_path: Path) -> None:
    live, files = live_run(tmp_path, n=2500, rotate_mb=0.25)  # below the YAML minimum, for speed
    assert len(files) >= 2
    got: list[Estimate] = []
    s = replay(list(reversed(files)), recorded_config(files), on_estimate=got.append, verify=True)
    assert s.mismatches == 0 and len(got) == len(live)
    assert all(a.x.tobytes() == b.x.tobytes() for a, b in zip(live, got, strict=True))


def test_cli_writes_the_estimate_csv_with_the_recorded_config(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture) -> None:
    live, files = live_run(tmp_path, n=200)
    out = tmp_path / "est.csv"
    assert main(["replay", *map(str, files), "--output", str(out), "--verify"]) == 0
    assert "bit for bit" in capsys.readouterr().err
    rows = list(csv.reader(out.open()))
    assert tuple(rows[0]) == CSV_COLUMNS
    assert rows[0][:6] == ["t", "q1", "q1_dot", "q2", "q2_dot", "lambda"]
    assert len(rows) == 1 + len(live)
    last = rows[-1]
    assert float(last[0]) == live[-1].t_board_us * 1e-6
    assert [float(v) for v in last[1:6]] == live[-1].x.tolist()  # repr floats: exact
    assert [float(v) for v in last[6:11]] == np.diag(live[-1].P).tolist()
    assert int(last[12]) == live[-1].n_used


def test_cli_reports_a_log_without_a_usable_file(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"nope")
    assert main(["replay", str(bad)]) == 2
    assert "not an MCAP file" in capsys.readouterr().err


def test_truncated_log_replays_up_to_its_last_chunk(tmp_path: Path) -> None:
    live, files = live_run(tmp_path, n=1500)
    data = files[0].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    got: list[Estimate] = []
    s = replay([cut], psn4(), on_estimate=got.append, verify=True)
    assert s.truncated_files == 1 and s.mismatches == 0
    assert 300 < len(got) < len(live)
    assert all(a.x.tobytes() == b.x.tobytes() for a, b in zip(live, got, strict=False))
    assert mcap_log.read_header(cut).config_text == psn4().text


def test_cli_stream_sends_the_replayed_estimates_to_a_controller(tmp_path: Path) -> None:
    from psn_daemon.client import EstimateClient
    live, files = live_run(tmp_path, n=300)
    with EstimateClient(port=0) as c:
        cfg = tmp_path / "c.yaml"
        cfg.write_text((ROOT / "config" / "psn4.yaml").read_text()
                       + f"\nstream:\n  destinations: [127.0.0.1:{c.port}]\n")
        assert main(["replay", *map(str, files), "--config", str(cfg), "--stream"]) == 0
        got = list(c.iter(timeout_s=0.3))
    assert [e.seq for e in got] == [e.seq for e in live]
    assert all(a.x.tobytes() == b.x.tobytes() for a, b in zip(live, got, strict=True))


def test_a_tuning_reload_and_a_reconnect_replay_at_the_same_point(tmp_path: Path) -> None:
    live, files = live_run(tmp_path, n=1200, reload_at=20_000, resync_at=40_000)
    assert any(e.flags & EstimateFlag.REINIT for e in live[200:])  # the reconnect re-initialised
    s = replay(files, recorded_config(files), verify=True)
    assert s.mismatches == 0 and s.estimates == len(live)
    # Ignoring the reload (the user's own --config) changes the estimates after it.
    s2 = replay(files, recorded_config(files), verify=True, follow_reloads=False)
    assert s2.mismatches > 0
