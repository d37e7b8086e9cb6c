"""The real-time loop against the simulated board (fast pacing) and its fault injection.

Each test runs a :class:`Daemon` in a thread on a :class:`SimBoard` pty and checks that the
daemon keeps running, recovers, re-initialises where it must and loses nothing it received
(every SAMPLES frame decoded after INFO becomes an estimate).
"""

from __future__ import annotations

import dataclasses
import random
import re
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from test_daemon_fakes import ROOT, psn4

from psn_daemon.config.board import BoardConfig
from psn_daemon.config.types import PsnConfig
from psn_daemon.daemon.runner import Daemon
from psn_daemon.errors import HandshakeError
from psn_daemon.messages import EstimateFlag, Health
from psn_daemon.sim.board import SimBoard
from psn_daemon.sim.scenario import loads_scenario
from psn_daemon.sinks.base import Sink

SCEN_DIR = ROOT / "config" / "scenarios"
BASE = (SCEN_DIR / "paper_4_1_stationary.yaml").read_text()


def scenario(extra: str = "") -> Any:
    """The stationary scenario, board held streaming past its end, plus ``extra`` YAML."""
    text = BASE + "\nboard:\n  at_end: hold\n" + extra
    return loads_scenario(text, source="<test scenario>", base_dir=SCEN_DIR)


def make_config(**board: Any) -> PsnConfig:
    cfg = psn4()
    kw: dict[str, Any] = {"reconnect_initial_s": 0.05, "reconnect_max_s": 0.2,
                          "handshake_timeout_s": 1.0}
    kw.update(board)
    return dataclasses.replace(cfg, sections={**cfg.sections, "board": BoardConfig(**kw)})


class Tap(Sink):
    """Keeps what the loop publishes (flags only, to stay small)."""

    name = "tap"

    def __init__(self) -> None:
        self.flags: list[int] = []
        self.seqs: list[int] = []
        self.events: list[tuple[str, str]] = []
        self.n_raw = 0
        self.n_truth = 0
        self.resyncs = 0
        self.reconfigs: list[Any] = []
        self.closed = 0

    def on_raw(self, wire: bytes, t_host_ns: int) -> None:
        self.n_raw += 1

    def on_estimate(self, est: Any, detail: Any = None) -> None:
        self.flags.append(int(est.flags))
        self.seqs.append(est.seq)

    def on_event(self, t_board_us: int | None, level: str, text: str) -> None:
        self.events.append((level, text))

    def on_truth(self, t_board_us: int, x_true: Any) -> None:
        self.n_truth += 1

    def on_resync(self, t_host_ns: int) -> None:
        self.resyncs += 1

    def on_reconfig(self, t_host_ns: int, cfg: Any) -> None:
        self.reconfigs.append(cfg)

    def close(self) -> None:
        self.closed += 1

    def saw(self, text: str) -> bool:
        return any(text in t for _, t in self.events)


def wait_for(pred: Callable[[], bool], timeout_s: float = 10.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


@contextmanager
def daemon(cfg: PsnConfig, port: str, sinks: list[Sink], **kw: Any
           ) -> Iterator[tuple[Daemon, dict[str, Any]]]:
    """A daemon running in a thread; ``out`` gets its return code or exception."""
    d = Daemon(cfg, port, sinks=sinks, read_timeout_s=0.01, rng=random.Random(0), **kw)
    out: dict[str, Any] = {}

    def target() -> None:
        try:
            out["rc"] = d.run()
        except BaseException as exc:
            out["exc"] = exc

    th = threading.Thread(target=target, daemon=True)
    th.start()
    try:
        yield d, out
    finally:
        d.request_stop()
        th.join(10.0)
        assert not th.is_alive(), "daemon did not stop"


@contextmanager
def running(cfg: PsnConfig, port: str, **kw: Any) -> Iterator[tuple[Daemon, Tap, dict[str, Any]]]:
    tap = Tap()
    with daemon(cfg, port, [tap], **kw) as (d, out):
        yield d, tap, out


def nothing_lost(d: Daemon) -> None:
    c = d.pipeline.counters
    assert c.estimates == c.samples - c.samples_before_info - c.diverged


def test_clean_run_streams_and_stops_with_stop_to_the_board(tmp_path: Path) -> None:
    with SimBoard(scenario(), fast=True) as board:
        with running(make_config(), board.port) as (d, tap, out):
            assert wait_for(lambda: len(tap.flags) > 2000)
            assert wait_for(lambda: d.monitor.health == Health.OK, 3.0), d.monitor.reasons
            assert tap.flags[0] & EstimateFlag.REINIT
            assert d.link_state == "streaming"
            doc = d.snapshot()
            assert doc["health"] == "OK" and doc["board"]["simulated"] is True
            assert doc["loop_us"]["p50"] > 0
        assert out.get("rc") == 0 and tap.closed == 1
        # the board is still running: our STOP reaches it
        assert wait_for(lambda: not board.firmware.streaming, 3.0), board.stats()
    nothing_lost(d)
    assert tap.n_truth > 0 and tap.n_raw >= len(tap.flags)


def test_port_gone_goes_stale_reconnects_and_reinitialises(tmp_path: Path) -> None:
    link = tmp_path / "psn-sim"
    sc = scenario("faults:\n  disconnects:\n    - {at_s: 3.0, reconnect_after_s: 0.4}\n")
    with SimBoard(sc, fast=True, link=link) as board, \
            running(make_config(), str(link)) as (d, tap, out):
        assert wait_for(lambda: d.monitor.health == Health.OK)  # before the unplug
        assert wait_for(lambda: d.n_disconnects == 1)
        assert wait_for(lambda: d.monitor.health == Health.STALE, 2.0)
        assert wait_for(lambda: d.n_connects >= 2 and d.link_state == "streaming", 10.0)
        n = len(tap.flags)
        assert wait_for(lambda: len(tap.flags) > n + 500)
        assert wait_for(lambda: d.monitor.health == Health.OK, 3.0), d.monitor.reasons
        assert board.transport.opens == 2
    assert "exc" not in out, out.get("exc")
    reinits = [i for i, f in enumerate(tap.flags) if f & EstimateFlag.REINIT]
    assert len(reinits) == 2  # the start and the reconnect
    assert tap.resyncs == 2
    assert sum(1 for lv, t in tap.events if "port lost" in t) == 1  # logged once
    assert tap.saw("health STALE"), "\n".join(t for _, t in tap.events)
    assert d.backoff.attempts == 0  # reset by the first good frame
    nothing_lost(d)


def test_corrupt_bytes_and_drops_are_counted_and_survived() -> None:
    sc = scenario("faults:\n  corrupt: {byte_rate: 2.0e-4}\n  drop: {frame_rate: 0.01}\n")
    with SimBoard(sc, fast=True) as board, running(make_config(), board.port) as (d, tap, out):
        assert wait_for(lambda: len(tap.flags) > 5000, 20.0)
        c = d.pipeline.refresh_counters()
        assert c.crc_errors + c.frame_errors > 0
        assert c.lost_frames > 0 and c.seq_gaps > 0
        assert d.link_state == "streaming" and d.n_connects == 1
    assert "exc" not in out
    assert sum(1 for f in tap.flags if f & EstimateFlag.SEQ_GAP) > 10
    assert sum(1 for f in tap.flags if f & EstimateFlag.REINIT) == 1
    nothing_lost(d)


@pytest.mark.parametrize("resume", [False, True])
def test_board_reboot_is_detected_and_reinitialised(resume: bool) -> None:
    sc = scenario(f"faults:\n  reboots:\n    - {{at_s: 1.0, resume: {str(resume).lower()}}}\n"
                  "  garbage_at_boot_bytes: 48\n")
    with SimBoard(sc, fast=True) as board, running(make_config(), board.port) as (d, tap, out):
        assert wait_for(lambda: board.firmware.counters.boots >= 2, 10.0)
        assert wait_for(lambda: d.pipeline.counters.reboots >= 1 or d.n_handshakes >= 2, 5.0)
        n = len(tap.flags)
        assert wait_for(lambda: len(tap.flags) > n + 1000, 10.0)
    assert "exc" not in out
    assert d.n_connects == 1  # the port stayed open
    reinits = sum(1 for f in tap.flags if f & EstimateFlag.REINIT)
    assert reinits == 2
    if not resume:
        assert d.n_handshakes == 2 and tap.saw("re-handshaking")
    else:
        assert d.pipeline.counters.reboots == 1
    assert d.pipeline.refresh_counters().garbage_bytes >= 48
    nothing_lost(d)


def test_silent_idle_board_is_rehandshaken_after_restart_after_s() -> None:
    """A reboot whose STATUS frames never arrive: the silence alone triggers the re-handshake."""
    sc = scenario("faults:\n  reboots:\n    - {at_s: 1.0, resume: false}\n"
                  "  drop: {frame_rate: 1.0, types: [status]}\n")
    with SimBoard(sc, fast=True) as board, running(make_config(), board.port) as (d, tap, out):
        assert wait_for(lambda: d.n_handshakes >= 2, 10.0)
        n = len(tap.flags)
        assert wait_for(lambda: len(tap.flags) > n + 500, 10.0)
    assert "exc" not in out
    assert tap.saw("no samples for") and d.n_connects == 1
    assert d.pipeline.last_status is None  # really no STATUS seen
    nothing_lost(d)


def test_stall_goes_stale_and_recovers_without_reconnect() -> None:
    sc = scenario("faults:\n  stalls:\n    - {at_s: 3.0, duration_ms: 400}\n")
    with SimBoard(sc, fast=True) as board, running(make_config(), board.port) as (d, tap, out):
        assert wait_for(lambda: d.monitor.health == Health.OK)  # before the stall
        assert wait_for(lambda: tap.saw("health STALE"), 10.0)
        assert wait_for(lambda: d.monitor.health != Health.STALE, 5.0)
        n = len(tap.flags)
        assert wait_for(lambda: len(tap.flags) > n + 500)
    assert "exc" not in out
    assert d.n_connects == 1 and d.n_handshakes == 1
    assert "no samples" in " ".join(t for _, t in tap.events)
    nothing_lost(d)


def test_config_that_does_not_match_the_board_is_fatal() -> None:
    cfg = make_config(gains=(1.0, 10.0, 100.0))
    with SimBoard(scenario(), fast=True) as board, running(cfg, board.port) as (d, tap, out):
        assert wait_for(lambda: "exc" in out or "rc" in out, 10.0)
        assert d.pipeline.counters.estimates == 0
    exc = out.get("exc")
    assert isinstance(exc, HandshakeError)
    assert "expects gains [1.0, 10.0, 100.0]" in str(exc) and "board" in str(exc)
    assert tap.closed == 1


def test_absent_port_is_retried_with_backoff_and_daemon_keeps_running(tmp_path: Path) -> None:
    with running(make_config(), str(tmp_path / "nope")) as (d, tap, out):
        assert wait_for(lambda: d.backoff.attempts >= 3, 5.0)
        assert d.monitor.health == Health.STALE and d.link_state == "down"
        assert sum(1 for _, t in tap.events if "port unavailable" in t) == 1
    assert out.get("rc") == 0


def test_sighup_reload_applies_filter_tuning_without_dropping_the_link(tmp_path: Path) -> None:
    src = (ROOT / "config" / "psn4.yaml").read_text()
    path = tmp_path / "psn.yaml"
    path.write_text(src)
    cfg = make_config()
    with SimBoard(scenario(), fast=True) as board, \
            running(cfg, board.port, config_path=path) as (d, tap, out):
        assert wait_for(lambda: len(tap.flags) > 500)
        tuned = re.sub(r"(?m)^  (gate_mahalanobis2|max_gap_s):.*$", "", src)
        tuned = tuned.replace("\nfilter:\n", "\nfilter:\n  max_gap_s: 0.25\n  gate_mahalanobis2: 16.0\n")
        path.write_text(tuned)
        d.request_reload()
        assert wait_for(lambda: d.n_reloads == 1, 3.0)
        assert d.pipeline.cfg.filter.gate_mahalanobis2 == 16.0
        assert d.pipeline.cfg.filter.max_gap_s == 0.25
        assert len(tap.reconfigs) == 1 and "gate_mahalanobis2: 16.0" in tap.reconfigs[0].text
        n = len(tap.flags)
        assert wait_for(lambda: len(tap.flags) > n + 500)
        path.write_text("filter: [broken")
        d.request_reload()
        assert wait_for(lambda: tap.saw("config not reloaded"), 3.0)
    assert "exc" not in out
    assert d.n_connects == 1 and d.n_handshakes == 1
    assert sum(1 for f in tap.flags if f & EstimateFlag.REINIT) == 1  # state carried over
    nothing_lost(d)


def test_the_loop_runs_on_a_frozen_heap_and_gives_it_back_on_exit() -> None:
    import gc

    frozen: list[int] = []
    with SimBoard(scenario(), fast=True) as board, \
            running(make_config(), board.port) as (d, tap, out):
        d.on_status = lambda doc: frozen.append(gc.get_freeze_count())
        assert wait_for(lambda: len(tap.flags) > 200 and bool(frozen))
    assert out.get("rc") == 0
    # Everything alive at start-up (modules, config, sinks) was exempt from collections...
    assert min(frozen) > 10_000
    # ...and is under normal collection again once run() returned.
    assert gc.get_freeze_count() == 0


def test_run_command_limits_blas_to_one_thread() -> None:
    """`psn-daemon run` switches every loaded OpenBLAS to one thread (numpy is imported while
    the CLI builds its parser, before the command is known), and sets the variables for
    libraries loaded later, unless the user chose a value."""
    import json
    import os
    import subprocess
    import sys

    code = ("import json, os, numpy, scipy.linalg\n"
            "from psn_daemon.cli.run import single_thread_blas\n"
            "print(json.dumps([single_thread_blas(), os.environ['OMP_NUM_THREADS'],"
            " os.environ['MKL_NUM_THREADS']]))\n")
    env = {k: v for k, v in os.environ.items()
           if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    env["MKL_NUM_THREADS"] = "3"  # a user's choice is kept
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=120, check=True)
    libs, omp, mkl = json.loads(res.stdout)
    assert libs and all(n == 1 for n in libs.values()), libs  # numpy's (and scipy's) copy
    assert any("numpy" in p for p in libs)
    assert omp == "1" and mkl == "3"
