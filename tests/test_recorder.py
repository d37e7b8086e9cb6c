"""Recorder and raw-log reader: what is recorded comes back, across rotation and after a crash."""

from __future__ import annotations

import dataclasses
import io
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from mcap.reader import make_reader

from psn_daemon.config.record import RecordConfig, parse_record
from psn_daemon.config.validate import Node
from psn_daemon.errors import ConfigError, InputError
from psn_daemon.messages import Estimate, EstimateFlag, Health, TrackState
from psn_daemon.offline import mcap_log
from psn_daemon.sinks import recorder as recorder_mod
from psn_daemon.sinks.recorder import McapRecorder, create

CFG_TEXT = "spec: psn-config/1\n# the config in use\n"


def est(seq: int, t_host_ns: int) -> Estimate:
    rng = np.random.default_rng(seq)
    return Estimate(seq=seq, t_board_us=1000 * seq, t_host_ns=t_host_ns, x=rng.normal(size=5),
                    P=np.diag(rng.random(5)), nis=float(seq), n_used=3, health=Health.OK,
                    flags=EstimateFlag.NONE)


def test_everything_recorded_reads_back_exactly(tmp_path: Path) -> None:
    rec = McapRecorder(RecordConfig(enabled=True, path=str(tmp_path / "r-{time}-{index:03d}.mcap")),
                       config_text=CFG_TEXT, config_source="/etc/psn.yaml")
    rng = np.random.default_rng(0)
    chunks = [(bytes(rng.integers(0, 256, rng.integers(1, 90), dtype=np.uint8)), 10_000 + 7 * i)
              for i in range(500)]
    for i, (data, t) in enumerate(chunks):
        rec.on_raw(data, t)
        rec.on_raw(bytearray(b"\x00"), t)  # a reusable buffer is copied, not aliased
        rec.on_estimate(est(i, t))
    rec.on_event(123, "WARN", "something happened")
    rec.close()
    rec.close()
    assert len(rec.files) == 1 and rec.n_raw == 1000 and rec.n_estimates == 500
    hdr = mcap_log.read_header(rec.files[0])
    assert hdr.config_text == CFG_TEXT and hdr.config_source == "/etc/psn.yaml" and hdr.index == 0
    raw = list(mcap_log.iter_raw(rec.files))
    assert [(m.data, m.t_host_ns) for m in raw[::2]] == chunks
    got = list(mcap_log.iter_estimates(rec.files))
    assert [e.seq for e in got] == list(range(500))
    assert all(np.array_equal(g.x, est(i, 0).x) and np.array_equal(g.P, est(i, 0).P)
               for i, g in enumerate(got))
    # The file is a complete, indexed MCAP that standard tools read with the seeking reader.
    with open(rec.files[0], "rb") as f:
        r = make_reader(f)
        assert r.get_summary().statistics.message_count == 2001  # + 500 JSON estimates
        assert [a.name for a in r.iter_attachments()] == ["config.yaml"]
        assert {m.name for m in r.iter_metadata()} >= {"psn.config", "psn.recording"}


def test_rotation_makes_complete_files_each_with_the_config(tmp_path: Path) -> None:
    rc = RecordConfig(enabled=True, path=str(tmp_path / "rot.mcap"), rotate_mb=1, chunk_kb=64,
                      flush_s=0.05, compression="none")
    rec = McapRecorder(rc, config_text=CFG_TEXT)
    rng = np.random.default_rng(1)
    n = 12_000
    for i in range(n):  # 12k × ~330 B ≈ 4 MB uncompressed
        rec.on_raw(rng.bytes(40), i)
        rec.on_estimate(est(i, i))
        if i % 500 == 0:
            time.sleep(0.06)  # let the periodic flush see the size grow
    rec.close()
    assert len(rec.files) >= 3
    assert [p.name for p in rec.files[:3]] == ["rot.mcap", "rot_001.mcap", "rot_002.mcap"]
    for p in rec.files:
        assert mcap_log.read_header(p).config_text == CFG_TEXT
        with open(p, "rb") as f:
            assert make_reader(f).get_summary() is not None  # finished, not truncated
        assert p.stat().st_size < 1.5 * 1024 * 1024
    # Given in any order, the files replay in recording order with nothing lost.
    seqs = [e.seq for e in mcap_log.iter_estimates(reversed(rec.files))]
    assert seqs == list(range(n))
    assert [m.t_host_ns for m in mcap_log.iter_raw(rec.files)] == list(range(n))


CRASH_CHILD = textwrap.dedent("""
    import sys, time
    import numpy as np
    from psn_daemon.config.record import RecordConfig
    from psn_daemon.sinks.recorder import McapRecorder
    rec = McapRecorder(RecordConfig(enabled=True, path=sys.argv[1], flush_s=0.05, chunk_kb=64),
                       config_text="crash: test\\n")
    i = 0
    while True:
        rec.on_raw(i.to_bytes(8, "little"), i)
        i += 1
        if i == 2000:
            print("go", flush=True)
        if i % 100 == 0:
            time.sleep(0.002)
""")


def test_a_file_cut_off_by_a_crash_reads_up_to_its_last_chunk(tmp_path: Path,
                                                              caplog: pytest.LogCaptureFixture
                                                              ) -> None:
    path = tmp_path / "crash.mcap"
    child = subprocess.Popen([sys.executable, "-c", CRASH_CHILD, str(path)], stdout=subprocess.PIPE)
    try:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == b"go"
        time.sleep(0.3)
    finally:
        os.kill(child.pid, signal.SIGKILL)
        child.wait()
    with open(path, "rb") as f, pytest.raises(Exception):  # noqa: B017 — the seeking reader fails
        list(make_reader(f).iter_messages())
    assert mcap_log.read_header(path).config_text == "crash: test\n"
    lf = mcap_log.LogFile(path)
    got = [int.from_bytes(m.data, "little") for m in lf.messages()]
    assert lf.truncated
    assert len(got) >= 2000 and got == list(range(len(got)))  # a gap-free prefix
    assert "cut off by a crash" in caplog.text


def test_bad_inputs_are_rejected_before_the_writer_and_counted(tmp_path: Path) -> None:
    rec = McapRecorder(RecordConfig(enabled=True, path=str(tmp_path / "b.mcap")))
    rec.on_raw(b"ok", 5)
    rec.on_raw(b"bad", 5.0)  # type: ignore[arg-type]  # a float time would break finish()
    rec.on_raw(b"bad", -1)
    rec.on_raw(b"bad", 1 << 64)
    rec.on_truth(7, np.arange(4.0))  # wrong shape
    rec.close()
    assert rec.n_rejected == 4 and rec.n_raw == 1
    assert [m.data for m in mcap_log.iter_raw(rec.files)] == [b"ok"]


def test_write_failure_stops_recording_without_raising_into_the_loop(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    class DiskFull(io.FileIO):
        budget = 4096

        def write(self, b):  # type: ignore[no-untyped-def]
            if DiskFull.budget < len(b):
                raise OSError(28, "No space left on device")
            DiskFull.budget -= len(b)
            return super().write(b)

    monkeypatch.setattr(recorder_mod, "open", lambda p, mode: DiskFull(p, "xb"), raising=False)
    rec = McapRecorder(RecordConfig(enabled=True, path=str(tmp_path / "full.mcap"), flush_s=0.01))
    for i in range(3000):
        rec.on_raw(bytes(100), i)
    time.sleep(0.2)
    for i in range(10):
        rec.on_raw(bytes(100), i)
    rec.close()
    assert rec.failed is not None and "No space left" in rec.failed
    assert rec.n_dropped >= 10
    assert "recorder stopped" in caplog.text


def test_an_existing_file_is_never_overwritten(tmp_path: Path) -> None:
    p = tmp_path / "x.mcap"
    p.write_bytes(b"precious")
    with pytest.raises(ConfigError, match="exists already"):
        McapRecorder(RecordConfig(enabled=True, path=str(p)))
    assert p.read_bytes() == b"precious"


def test_record_section_and_the_run_override(tmp_path: Path) -> None:
    assert parse_record(Node({}, "c.yaml", "record")) == RecordConfig()
    with pytest.raises(ConfigError, match=r"record\.path: path template"):
        parse_record(Node({"path": "a-{date}.mcap"}, "c.yaml", "record"))
    with pytest.raises(ConfigError, match="at least 1 MiB"):
        parse_record(Node({"rotate_mb": 0.5}, "c.yaml", "record"))
    cfg = SimpleNamespace(sections={"record": RecordConfig()}, text=CFG_TEXT, source="c.yaml")
    assert create(cfg, SimpleNamespace(record=None)) is None  # off by default
    rec = create(cfg, SimpleNamespace(record=str(tmp_path) + "/"))  # a directory
    assert rec is not None
    rec.close()
    assert rec.files[0].parent == tmp_path and rec.files[0].name.startswith("psn-")
    assert mcap_log.read_header(rec.files[0]).config_source == "c.yaml"


def test_reader_rejects_files_that_are_not_psn_recordings(tmp_path: Path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    with pytest.raises(InputError, match="not an MCAP file"):
        mcap_log.read_header(junk)
    with pytest.raises(InputError, match="cannot open"):
        mcap_log.read_header(tmp_path / "missing.mcap")


def test_estimates_are_also_recorded_as_json_that_generic_mcap_readers_decode(
        tmp_path: Path) -> None:
    import json

    import jsonschema

    rec = McapRecorder(RecordConfig(enabled=True, path=str(tmp_path / "j.mcap")))
    ests = [est(i, 1_000 + i) for i in range(50)]
    ests[7] = dataclasses.replace(ests[7], nis=math.nan, flags=EstimateFlag.NO_UPDATE
                                  | EstimateFlag.REINIT, index=7)
    ests[8] = dataclasses.replace(ests[8], x=np.full(5, math.nan), P=np.full((5, 5), math.nan),
                                  track=TrackState.NO_OBJECT, track_age_s=2.5)
    ests[9] = dataclasses.replace(ests[9], track=TrackState.LOST, track_age_s=0.031)
    for i, e in enumerate(ests):
        rec.on_estimate(dataclasses.replace(e, index=i))
    rec.close()
    with open(rec.files[0], "rb") as f:
        r = make_reader(f)
        chans = {c.topic: c for c in r.get_summary().channels.values()}
        schemas = r.get_summary().schemas
        ch = chans[recorder_mod.TOPIC_ESTIMATE_JSON]
        sch = schemas[ch.schema_id]
        assert ch.message_encoding == "json" and sch.encoding == "jsonschema"
        schema = json.loads(sch.data)
        jsonschema.Draft202012Validator.check_schema(schema)
        msgs = [(m.log_time, json.loads(m.data)) for _, _, m in
                r.iter_messages(topics=[recorder_mod.TOPIC_ESTIMATE_JSON])]
        raw = [m.log_time for _, _, m in r.iter_messages(topics=[recorder_mod.TOPIC_ESTIMATE])]
    assert len(msgs) == 50 and [t for t, _ in msgs] == raw  # each at its datagram's time
    for i, (_, doc) in enumerate(msgs):
        jsonschema.validate(doc, schema)
        e = ests[i]
        assert doc["index"] == i and doc["seq"] == e.seq and doc["t_board_us"] == e.t_board_us
        assert doc["track"] == e.track.name and doc["track_age_s"] == e.track_age_s
        assert doc["object_class"] == e.object_class.name
        assert doc["size"] == (e.size if e.size == e.size else None)
        if i == 8:                # NO_OBJECT: no state, as null (JSON has no NaN)
            assert set(doc["x"].values()) == {None} and set(doc["P"]) == {None}
            continue
        assert [doc["x"][k] for k in ("q1_mm", "q1_dot_mm_s", "q2_mm", "q2_dot_mm_s",
                                      "lambda")] == e.x.tolist()
        assert doc["P"] == e.P.ravel().tolist() and doc["health"] == "OK"
        assert doc["sigma"]["q2_mm"] == math.sqrt(e.P[2, 2])
    assert msgs[9][1]["track"] == "LOST" and msgs[0][1]["track"] == "TRACKING"
    # A datagram of stream format 2 (a recording of a daemon without a supervisor): null.
    from psn_daemon.client import DATAGRAM_V2
    from psn_daemon.sinks.udp_stream import encode
    v3 = encode(ests[0])
    doc2 = json.loads(recorder_mod.estimate_json(
        v3[:4] + (2).to_bytes(2, "little") + DATAGRAM_V2.size.to_bytes(2, "little")
        + v3[8:DATAGRAM_V2.size]))
    jsonschema.validate(doc2, schema)
    assert doc2["track"] is None and doc2["track_age_s"] is None
    assert msgs[7][1]["nis"] is None and msgs[7][1]["flag_names"] == ["REINIT", "NO_UPDATE"]
    # The raw estimate datagrams are untouched: replay and its --verify read those.
    assert [g.index for g in mcap_log.iter_estimates(rec.files)] == list(range(50))
