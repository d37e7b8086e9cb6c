"""Recognition through the daemon's pipeline: the datagram carries it, replay reproduces it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from test_daemon_fakes import PSN4, FakeBoard

from psn_daemon.config import loads_config
from psn_daemon.config.record import RecordConfig
from psn_daemon.daemon.pipeline import Pipeline
from psn_daemon.estimation.bank import RecognitionBank
from psn_daemon.messages import Estimate, ObjectClass, TrackState
from psn_daemon.offline import mcap_log
from psn_daemon.offline.replay import recorded_config, replay
from psn_daemon.sinks.base import Sink
from psn_daemon.sinks.recorder import McapRecorder

TEXT = Path(PSN4).read_text()


class Keep(Sink):
    def __init__(self) -> None:
        self.est: list[Estimate] = []

    def on_estimate(self, est, detail=None) -> None:  # type: ignore[no-untyped-def]
        self.est.append(est)


def test_a_recognising_daemon_records_and_replays_its_recognition_bit_for_bit(
        tmp_path: Path) -> None:
    text = TEXT.replace("  shape: cylinder\n  radius: 32.75", "  candidates: [cylinder_radius, plane]"
                        "\n  radius: 32.75")
    assert text != TEXT
    cfg = loads_config(text, base_dir=Path(PSN4).parent)
    assert cfg.object.candidates == ("cylinder_radius", "plane")
    b = FakeBoard(cfg)               # its truth: a cylinder of the config's radius, 32.75 mm
    wire = bytearray(b.info_frame())
    for i in range(1200):
        b.x_true[0] = 2.0 + 3.0 * np.sin(i / 300)
        wire += b.samples(1)
    rec = McapRecorder(RecordConfig(enabled=True, path=str(tmp_path / "rec.mcap"), chunk_kb=16,
                                    flush_s=0.01, compression="none"),
                       config_text=cfg.text, config_source=cfg.source)
    keep = Keep()
    pipe = Pipeline(cfg, sinks=[rec, keep])
    assert isinstance(pipe.estimator.sup, RecognitionBank)
    rng = np.random.default_rng(3)
    i, t = 0, 1_000_000_000
    while i < len(wire):
        k = int(rng.integers(1, 400))
        pipe.feed(bytes(wire[i:i + k]), t)
        i += k
        t += 500_000
    rec.close()
    live = keep.est
    tracking = [e for e in live if e.track is TrackState.TRACKING]
    assert tracking and all(e.object_class is ObjectClass.CYLINDER for e in tracking)
    assert abs(tracking[-1].size - 32.75) < 2.0 and tracking[-1].object_p > 0.9
    assert all(e.object_class is ObjectClass.UNKNOWN for e in live
               if e.track is not TrackState.TRACKING)
    # the recording holds version 4 datagrams; replay reproduces every estimate, recognition too
    recorded = list(mcap_log.iter_estimates(rec.files))
    assert recorded[-1].version == 4 and recorded[-1].object_class is ObjectClass.CYLINDER
    got: list[Estimate] = []
    s = replay(rec.files, recorded_config(rec.files), on_estimate=got.append, verify=True)
    assert s.mismatches == 0 and s.estimates == len(live)
    for a, c in zip(live, got, strict=True):
        assert (a.object_class, a.track) == (c.object_class, c.track)
        assert np.array_equal([a.object_p, a.size, a.size_sigma],
                              [c.object_p, c.size, c.size_sigma], equal_nan=True)
