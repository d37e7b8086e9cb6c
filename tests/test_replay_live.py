"""The whole path on the simulated board: `psn-daemon run --sim --record` streams every estimate
to a client in another process, and `replay` of the recording reproduces each one bit for bit."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from firmware_protocol import StreamDecoder
from firmware_protocol.messages import Info, Samples
from psn_daemon.client import EstimateClient, StreamEstimate
from psn_daemon.messages import Estimate
from psn_daemon.offline import mcap_log
from psn_daemon.offline.replay import recorded_config, replay

ROOT = Path(__file__).resolve().parent.parent


def test_live_run_streams_every_estimate_and_replays_bit_for_bit(tmp_path: Path) -> None:
    with EstimateClient(port=0) as client:
        cfg = tmp_path / "psn4.yaml"
        cfg.write_text((ROOT / "config" / "psn4.yaml").read_text()
                       + f"\nstream:\n  destinations: [127.0.0.1:{client.port}]\n")
        scen = tmp_path / "scenario.yaml"
        scen.write_text((ROOT / "config" / "scenarios" / "paper_4_1_stationary.yaml").read_text()
                        .replace("config: ../psn4.yaml", f"config: {cfg}")
                        .replace("duration_s: ", "duration_s: 2.0  # was ", 1))
        daemon = subprocess.Popen(
            [sys.executable, "-m", "psn_daemon.cli.main", "run", "--config", str(cfg),
             "--sim", str(scen), "--sim-fast", "--record", str(tmp_path / "rec") + "/",
             "--status-socket", "none", "--status-line", "off"],
            stderr=subprocess.PIPE, text=True)
        streamed: list[StreamEstimate] = []
        try:
            while daemon.poll() is None:
                streamed += client.iter(timeout_s=0.2)
            streamed += client.iter(timeout_s=0.5)
        finally:
            daemon.kill()
            _, err = daemon.communicate()
        assert daemon.returncode == 0, err
    files = sorted((tmp_path / "rec").glob("*.mcap"))
    assert len(files) == 1

    # Every SAMPLES frame the board sent (after its first INFO) became one streamed estimate,
    # received in order by the client in this process.
    dec = StreamDecoder()
    seqs: list[int] = []
    seen_info = False
    for m in mcap_log.iter_raw(files):
        for fr in dec.feed(m.data):
            seen_info |= type(fr.msg) is Info
            if type(fr.msg) is Samples and seen_info:
                seqs.append(fr.seq)
    assert len(seqs) >= 2000
    assert [e.seq for e in streamed] == seqs
    recorded = list(mcap_log.iter_estimates(files))
    assert [e.seq for e in recorded] == seqs

    # Replay with the recorded config: the same estimates, bit for bit.
    replayed: list[Estimate] = []
    summary = replay(files, recorded_config(files), on_estimate=replayed.append, verify=True)
    assert summary.mismatches == 0 and len(replayed) == len(streamed)
    for live, rep in zip(streamed, replayed, strict=True):
        assert live.seq == rep.seq and live.t_board_us == rep.t_board_us
        assert live.x.tobytes() == np.asarray(rep.x).tobytes()
        assert live.P.tobytes() == np.asarray(rep.P).tobytes()
        assert live.t_host_ns == rep.t_host_ns
