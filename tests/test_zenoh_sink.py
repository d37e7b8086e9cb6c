"""The Zenoh sink: what it publishes reaches a subscriber over loopback TCP in the documented
encodings, it thins the detail as the schedule says, answers the layout to late subscribers,
publishes health, and a session that cannot open costs one log line and nothing else. Every
session binds a free loopback port of its own; nothing leaves the host."""

from __future__ import annotations

import dataclasses
import logging
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")

from test_daemon_fakes import PSN4, ROOT, psn4  # noqa: E402
from test_daemon_run import SCEN_DIR, daemon, make_config  # noqa: E402

from psn_daemon.config.zenoh import ZenohConfig  # noqa: E402
from psn_daemon.messages import Estimate, EstimateFlag, Health, TrackState  # noqa: E402
from psn_daemon.publish import encoding as enc  # noqa: E402
from psn_daemon.publish.session import open_session  # noqa: E402
from psn_daemon.sim.board import SimBoard  # noqa: E402
from psn_daemon.sim.scenario import loads_scenario  # noqa: E402
from psn_daemon.sinks import zenoh_sink  # noqa: E402
from psn_daemon.sinks.base import StepDetail  # noqa: E402
from psn_daemon.sinks.udp_stream import encode as encode_datagram  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for(pred: Callable[[], bool], timeout_s: float = 10.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.005)
    return pred()


class Subscriber:
    """A second session on loopback TCP keeping every sample under ``psn/**``."""

    def __init__(self, endpoint: str) -> None:
        self.session = open_session(ZenohConfig(listen=(), connect=(endpoint,)))
        self.samples: list[tuple[str, bytes, int]] = []
        self._lock = threading.Lock()
        self._sub = self.session.declare_subscriber(enc.selector(), self._on)

    def _on(self, sample: Any) -> None:
        t = time.monotonic_ns()
        with self._lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes(), t))

    def of(self, topic: str) -> list[bytes]:
        with self._lock:
            return [b for k, b, _ in self.samples if k.endswith("/" + topic)]

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


@contextmanager
def publishing(device: str = "dev", **kw: Any) -> Iterator[tuple[zenoh_sink.ZenohSink, Subscriber]]:
    port = free_port()
    cfg = psn4()
    zc = ZenohConfig(device=device, listen=(f"tcp/127.0.0.1:{port}",), **kw)
    cfg = dataclasses.replace(cfg, sections={**cfg.sections, "zenoh": zc})
    sink = zenoh_sink.create(cfg)
    assert sink is not None
    sub = Subscriber(f"tcp/127.0.0.1:{port}")
    try:
        assert wait_for(lambda: sink.matched("estimate") and sink.matched("detail"))
        yield sink, sub
    finally:
        sub.close()
        sink.close()


def estimate(i: int, flags: EstimateFlag = EstimateFlag.NONE,
             health: Health = Health.OK) -> Estimate:
    x = np.array([1.0 + i, 0.5, 70.0, -0.5, 1.0])
    return Estimate(seq=3 * i, t_board_us=i * 1000, t_host_ns=time.monotonic_ns(), x=x,
                    P=np.diag([1.0, 2.0, 3.0, 4.0, 5.0]), nis=0.5, n_used=4, health=health,
                    flags=flags, index=i, track=TrackState.TRACKING, track_age_s=i * 1e-3)


def step_detail(i: int, gain: int) -> StepDetail:
    return StepDetail(counts=(i, i + 1, i + 2, i + 3), gain_idx=(gain,) * 4,
                      signal=(1.0 * i, 2.0, 3.0, 4.0), h_pred=(1.5, 2.5, 3.5, 4.5),
                      innovation=(-0.5, -0.5, -0.5, float("nan")), status=(0, 0, 0, 1),
                      loop_us=20.0 + i)


def test_every_topic_reaches_a_subscriber_in_its_encoding() -> None:
    with publishing("left") as (sink, sub):
        for i in range(300):
            flags = EstimateFlag.GATED if i == 102 else EstimateFlag.NONE
            sink.on_estimate(estimate(i, flags), step_detail(i, 1 if i >= 201 else 0))
        sink.on_event(1234, "WARN", "gain switch on s2")
        sink.on_event(None, "ERROR", "port lost")
        sink.on_truth(5000, np.array([1.0, 2.0, 3.0, 4.0, 5.0]))
        assert wait_for(lambda: len(sub.of("estimate")) == 300 and len(sub.of("sim_truth")) == 1
                        and len(sub.of("event")) == 2)
        ests = [enc.decode_estimate(b) for b in sub.of("estimate")]
        assert [e.index for e in ests] == list(range(300))
        assert ests[7].x[0] == 8.0 and ests[7].P[3, 3] == 4.0 and ests[7].seq == 21
        # 200 Hz of board time (every 5th step), the notable steps (gated at 102, the gain
        # switch at 201) and the step after each; all at once, as the loop catching up does
        # (the first step is notable: its gains are new)
        want = sorted({i for i in range(300) if i % 5 == 0} | {1, 102, 103, 201, 202})
        assert wait_for(lambda: len(sub.of("detail")) == len(want))
        details = [enc.decode_detail(b) for b in sub.of("detail")]
        assert [d.index for d in details] == want
        d = details[want.index(103)]
        assert (d.t_board_us, d.counts, d.gain_idx, d.signal[0], d.status, d.loop_us) == \
            (103_000, (103, 104, 105, 106), (0,) * 4, 103.0, (0, 0, 0, 1), 123.0)
        assert np.isnan(d.innovation[3]) and d.h_pred == (1.5, 2.5, 3.5, 4.5)
        evs = [enc.decode_event(b) for b in sub.of("event")]
        assert [(e.number, e.t_board_us, e.level, e.text) for e in evs] == \
            [(0, 1234, "WARN", "gain switch on s2"), (1, None, "ERROR", "port lost")]
        assert enc.decode_truth(sub.of("sim_truth")[0]) == enc.Truth(5000, (1.0, 2.0, 3.0, 4.0,
                                                                             5.0))
        assert sink.sent["estimate"] == 300 and sink.n_errors == 0


def test_a_late_subscriber_gets_the_layout_from_the_queryable() -> None:
    with publishing("right") as (sink, sub):
        replies = list(sub.session.get(enc.selector("info"), timeout=5.0))
        infos = [enc.decode_info(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]
        assert [i.device for i in infos] == ["right"]
        cfg = psn4()
        assert infos[0].sensor_names == cfg.sensor_names
        assert infos[0].sensors[2].x_mm == cfg.sensors[2].x
        assert infos[0].formats == enc.FORMAT_VERSIONS
        # a reload changes what the queryable answers
        moved = dataclasses.replace(cfg, sensors=(dataclasses.replace(cfg.sensors[0], x=-31.0),
                                                  *cfg.sensors[1:]))
        sink.on_reconfig(0, moved)
        r = next(iter(sub.session.get(sink.keys.info, timeout=5.0)))
        assert enc.decode_info(r.ok.payload.to_bytes()).sensors[0].x_mm == -31.0


def test_the_stream_sinks_datagram_is_forwarded_not_packed_again() -> None:
    class Source:
        est: Estimate | None = None

        def wire_of(self, est: Estimate) -> bytearray | None:
            return bytearray(encode_datagram(est, 777)) if est is self.est else None

    with publishing() as (sink, sub):
        src = Source()
        sink.wire_source = src
        a, b = estimate(0), estimate(1)
        src.est = a
        sink.on_estimate(a)
        sink.on_estimate(b)    # not the source's: packed by the sink itself
        assert wait_for(lambda: len(sub.of("estimate")) == 2)
        got = [enc.decode_estimate(x) for x in sub.of("estimate")]
        assert got[0].t_send_ns == 777 and sub.of("estimate")[0] == encode_datagram(a, 777)
        assert got[1].index == 1 and got[1].t_send_ns != 777


def test_health_once_a_second_and_at_once_on_a_change() -> None:
    doc: dict[str, Any] = {"health": "OK", "reasons": [], "uptime_s": 1.0}
    with publishing() as (sink, sub):
        assert wait_for(lambda: sink.matched("health"))
        sink.status_source = lambda: dict(doc)
        t0 = time.monotonic()
        assert wait_for(lambda: any(enc.decode_health(b).status is not None
                                    for b in sub.of("health")), 3.0)
        doc.update(health="WARN", reasons=["NIS average 9.00 vs expected 3.00"])
        sink.on_event(None, "WARN", "health WARN: NIS average 9.00 vs expected 3.00")
        assert wait_for(lambda: enc.decode_health(sub.of("health")[-1]).health is Health.WARN,
                        0.9)   # before the next periodic report
        last = enc.decode_health(sub.of("health")[-1])
        assert last.reasons == ("NIS average 9.00 vs expected 3.00",)
        assert last.status["uptime_s"] == 1.0
        n = len(sub.of("health"))
        time.sleep(2.5)
        assert 1 <= len(sub.of("health")) - n <= 3   # periodic, about once a second, no flood
        assert time.monotonic() - t0 < 10


def test_health_without_a_status_source_follows_the_estimates() -> None:
    with publishing() as (sink, sub):
        assert wait_for(lambda: sink.matched("health"))
        sink.on_estimate(estimate(0, health=Health.ERROR))
        assert wait_for(lambda: any(enc.decode_health(b).health is Health.ERROR
                                    for b in sub.of("health")), 0.9)


def _listening_socket() -> socket.socket:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    return s


@pytest.mark.parametrize("where", ["taken", "not-here"])
def test_a_session_that_cannot_open_is_one_line_and_no_sink(
        where: str, caplog: pytest.LogCaptureFixture, capfd: pytest.CaptureFixture[str]) -> None:
    with _listening_socket() as s:
        ep = (f"tcp/127.0.0.1:{s.getsockname()[1]}" if where == "taken"
              else f"tcp/192.0.2.1:{free_port()}")   # TEST-NET-1: no address of this host
        cfg = psn4()
        cfg = dataclasses.replace(cfg, sections={**cfg.sections,
                                                 "zenoh": ZenohConfig(listen=(ep,))})
        with caplog.at_level(logging.INFO):
            assert zenoh_sink.create(cfg) is None
    lines = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(lines) == 1 and "zenoh: cannot open a session" in lines[0].getMessage()
    assert ep.split("/")[1] in lines[0].getMessage()
    assert "running without" in lines[0].getMessage()
    assert capfd.readouterr().err == ""        # nor a line of Zenoh's own


def test_the_daemon_runs_on_when_zenoh_cannot_open(tmp_path: Any) -> None:
    text = (SCEN_DIR / "paper_4_1_stationary.yaml").read_text()
    text = text.replace("duration_s: 10.0", "duration_s: 1.0").replace(
        "config: ../psn4.yaml", f"config: {PSN4}")
    scen = tmp_path / "short.yaml"
    scen.write_text(text + "\nboard:\n  at_end: stop\n")
    with _listening_socket() as s:
        res = subprocess.run(
            [sys.executable, "-m", "psn_daemon.cli.main", "run", "--config", str(PSN4),
             "--sim", str(scen), "--status-line", "off", "--status-socket", "none",
             "--sinks", "zenoh", "--zenoh-listen", f"tcp/127.0.0.1:{s.getsockname()[1]}"],
            capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert res.returncode == 0, res.stderr[-2000:]
    zlines = [ln for ln in res.stderr.splitlines() if "zenoh" in ln.lower()]
    assert len(zlines) == 1 and "cannot open a session" in zlines[0], res.stderr[-2000:]


def test_every_estimate_of_a_daemon_run_reaches_a_subscriber() -> None:
    """3 s at 1 kHz on the simulated board, paced in real time: none lost (by index); the
    health carries the daemon's status document; the link's events arrive too."""
    text = (SCEN_DIR / "paper_4_1_stationary.yaml").read_text().replace(
        "duration_s: 10.0", "duration_s: 3.0")
    scen = loads_scenario(text + "\nboard:\n  at_end: stop\n", source="<3 s>",
                          base_dir=SCEN_DIR)
    port = free_port()
    cfg = make_config()
    cfg = dataclasses.replace(cfg, sections={**cfg.sections, "zenoh": ZenohConfig(
        device="sim", listen=(f"tcp/127.0.0.1:{port}",))})
    sink = zenoh_sink.create(cfg)
    assert sink is not None
    sub = Subscriber(f"tcp/127.0.0.1:{port}")
    try:
        assert wait_for(lambda: sink.matched("estimate"))
        with SimBoard(scen, fast=False) as board, \
                daemon(cfg, board.port, [sink]) as (d, out):
            assert board.wait_finished(30.0)
            n = d.pipeline.counters.estimates
            assert n >= 2500
            assert wait_for(lambda: len(sub.of("estimate")) >= n, 5.0)
            assert wait_for(lambda: any(enc.decode_health(b).status is not None
                                        for b in sub.of("health")), 3.0)
        assert "exc" not in out, out.get("exc")
        n = d.pipeline.counters.estimates
        assert wait_for(lambda: len(sub.of("estimate")) >= n, 5.0)
        idx = [enc.decode_estimate(b).index for b in sub.of("estimate")]
        assert idx == list(range(n)), f"{n - len(set(idx))} of {n} lost"
        assert sink.sent["estimate"] == n and sink.n_errors == 0
        assert sub.of("detail") and all(enc.decode_detail(b).m == 4 for b in sub.of("detail"))
        texts = [enc.decode_event(b).text for b in sub.of("event")]
        assert any("connected to board" in t for t in texts), texts
        h = [enc.decode_health(b) for b in sub.of("health")]
        assert any(r.status is not None and r.status["board"] is not None for r in h)
    finally:
        sub.close()
        sink.close()
