"""End-to-end behaviours of the daemon on the simulated board that a controller or an operator
relies on: lost datagrams are detectable, health is right from the first estimate, a board
reboot shows in health, port misconfigurations are fatal with a clear message, a finished
simulated board is not restarted, and SIGHUP reloads the sensor model."""

from __future__ import annotations

import itertools
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from test_daemon_fakes import ROOT
from test_daemon_run import SCEN_DIR, daemon, make_config, scenario, wait_for

from psn_daemon.cli.main import main
from psn_daemon.client import EstimateClient, GapCounter
from psn_daemon.config import load_config
from psn_daemon.config.stream import Destination
from psn_daemon.daemon.health import HealthMonitor
from psn_daemon.daemon.pipeline import PipelineCounters
from psn_daemon.errors import PortBusyError, PortNotSerialError
from psn_daemon.link import open_link
from psn_daemon.messages import EstimateFlag, Health
from psn_daemon.sim.board import SimBoard
from psn_daemon.sim.scenario import loads_scenario
from psn_daemon.sinks.base import Sink
from psn_daemon.sinks.udp_stream import UdpStreamSink

PSN4 = str(ROOT / "config" / "psn4.yaml")


class Record(Sink):
    """Keeps each estimate's seq, index, health and flags, and the events."""

    name = "record"

    def __init__(self) -> None:
        self.rows: list[tuple[int, int, Health, int]] = []
        self.events: list[tuple[str, str]] = []

    def on_estimate(self, est: Any, detail: Any = None) -> None:
        self.rows.append((est.seq, est.index, est.health, int(est.flags)))

    def on_event(self, t_board_us: int | None, level: str, text: str) -> None:
        self.events.append((level, text))

    def saw(self, text: str) -> bool:
        return any(text in t for _, t in self.events)


def test_datagram_index_counts_estimates_while_board_seq_steps_over_other_frames() -> None:
    rec = Record()
    with EstimateClient(port=0) as client:
        sink = UdpStreamSink((Destination("127.0.0.1", client.port),))
        with SimBoard(scenario(), fast=True) as board, \
                daemon(make_config(), board.port, [sink, rec]) as (d, out):
            assert wait_for(lambda: len(rec.rows) > 3000, 20.0)
        got = list(client.iter(timeout_s=0.5))
    assert "exc" not in out
    assert len(got) == len(rec.rows) == d.pipeline.counters.estimates
    gaps = GapCounter()
    assert sum(gaps.add(e) for e in got) == 0 and gaps.lost == 0
    assert [e.index for e in got] == list(range(len(got)))
    # seq is the board's counter over SAMPLES and SIM_TRUTH (and STATUS, LOG): it steps by 2+.
    steps = [b.seq - a.seq for a, b in itertools.pairwise(got)]
    assert min(steps) >= 2


def test_health_is_right_from_the_first_estimate_and_after_a_stall() -> None:
    rec = Record()
    sc = scenario("faults:\n  stalls:\n    - {at_s: 2.0, duration_ms: 400}\n")
    with SimBoard(sc, fast=True) as board, daemon(make_config(), board.port, [rec]) as (_d, out):
        assert wait_for(lambda: rec.saw("health STALE"), 10.0)     # the stall
        n = len(rec.rows)
        assert wait_for(lambda: len(rec.rows) > n + 500, 10.0)
    assert "exc" not in out
    health = [h for _, _, h, _ in rec.rows]
    assert rec.rows[0][3] & EstimateFlag.REINIT
    assert health[:500] == [Health.OK] * 500, sorted(set(health[:500]))
    # The first estimate after the silence: samples flow again, so not STALE.
    assert Health.STALE not in health, health.index(Health.STALE)


def test_a_board_reboot_is_a_warn_with_its_reason_then_ok_again() -> None:
    rec = Record()
    sc = scenario("faults:\n  reboots:\n    - {at_s: 1.5, resume: true}\n")
    with SimBoard(sc, fast=True) as board, daemon(make_config(), board.port, [rec]) as (d, out):
        assert wait_for(lambda: d.pipeline.counters.reboots >= 1, 10.0)
        assert wait_for(lambda: d.monitor.health == Health.WARN, 2.0), d.monitor.reasons
        assert any("board rebooted" in r for r in d.monitor.reasons)
        # WARN on the estimates after the reboot too, for the health window, then OK.
        assert wait_for(lambda: d.monitor.health == Health.OK, 8.0), d.monitor.reasons
    assert "exc" not in out
    assert rec.saw("health WARN: board rebooted")
    after = [h for _, _, h, f in rec.rows[next(i for i, r in enumerate(rec.rows[1:], 1)
                                               if r[3] & EstimateFlag.REINIT):]]
    # From the re-initialising estimate on, not from the next 10 Hz tick.
    assert after[0] == after[200] == Health.WARN and after[-1] == Health.OK


def test_health_monitor_warns_for_the_window_after_a_reboot() -> None:
    m = HealthMonitor(4, stale_after_s=1.0)
    c = PipelineCounters(frames=100, samples=100)
    assert m.evaluate(0.0, "streaming", None, c) == Health.OK
    c.frames = c.samples = 200
    c.reboots = 1
    assert m.evaluate(0.1, "streaming", None, c) == Health.WARN
    assert m.reasons == ("board rebooted in the last 5 s",)
    for k in range(2, 60):
        c.frames = c.samples = 100 * (k + 1)
        h = m.evaluate(0.1 * k, "streaming", None, c)
    assert h == Health.OK  # 5.9 s later


@pytest.mark.parametrize("kind", ["devnull", "file", "dir"])
def test_a_port_that_is_not_a_serial_device_exits_2_at_once(
        tmp_path: Path, kind: str, capsys: pytest.CaptureFixture[str]) -> None:
    port = {"devnull": "/dev/null", "file": str(tmp_path / "ttyUSB0"), "dir": str(tmp_path)}[kind]
    if kind == "file":
        Path(port).write_bytes(b"")
    with pytest.raises(PortNotSerialError):
        open_link(port)
    t0 = time.monotonic()
    rc = main(["run", "--config", PSN4, "--port", port, "--status-socket", "none",
               "--status-line", "off", "--sinks", ""])
    assert rc == 2 and time.monotonic() - t0 < 10.0
    err = capsys.readouterr().err
    assert f"{port} is a" in err and "not a serial" in err and "retrying" not in err


HOLD = ("import sys, time\nfrom psn_daemon.link import open_link\n"
        "link = open_link(sys.argv[1])\nprint('held', flush=True)\ntime.sleep(60)\n")


@contextmanager
def held(port: str) -> Iterator[subprocess.Popen[str]]:
    p = subprocess.Popen([sys.executable, "-c", HOLD, port], stdout=subprocess.PIPE, text=True,
                         cwd=ROOT)
    try:
        assert p.stdout is not None and p.stdout.readline().strip() == "held"
        yield p
    finally:
        p.kill()
        p.wait()


def test_a_port_held_by_another_process_exits_2_naming_it(
        capsys: pytest.CaptureFixture[str]) -> None:
    with SimBoard(scenario(), fast=True) as board, held(board.port) as holder:
        with pytest.raises(PortBusyError) as ei:
            open_link(board.port)
        assert ei.value.holder is not None and f"pid {holder.pid}" in ei.value.holder
        rc = main(["run", "--config", PSN4, "--port", board.port, "--status-socket", "none",
                   "--status-line", "off", "--sinks", ""])
        err = capsys.readouterr().err
    assert rc == 2
    assert f"{board.port} is in use by pid {holder.pid}" in err and "--wait-for-port" in err


def test_wait_for_port_retries_until_the_holder_lets_go() -> None:
    rec = Record()
    with SimBoard(scenario(), fast=True) as board:
        with held(board.port), daemon(make_config(), board.port, [rec],
                                      wait_for_port=True) as (d, out):
            assert wait_for(lambda: d.backoff.attempts >= 2, 5.0)
            assert d.link_state == "down" and rec.saw("is in use by pid")
            assert "exc" not in out
        # (daemon stopped; holder gone) a new daemon waiting for the port gets it at once
        with held(board.port) as holder, daemon(make_config(), board.port, [rec],
                                                wait_for_port=True) as (d, out):
            assert wait_for(lambda: d.backoff.attempts >= 1, 5.0)
            holder.kill()
            assert wait_for(lambda: d.link_state == "streaming", 10.0)
            assert wait_for(lambda: d.pipeline.counters.estimates > 200, 10.0)
    assert "exc" not in out


def finishing_scenario(duration_s: float = 1.5) -> Any:
    text = (SCEN_DIR / "paper_4_1_stationary.yaml").read_text().replace(
        "duration_s: 10.0", f"duration_s: {duration_s}")
    return loads_scenario(text + "\nboard:\n  at_end: stop\n", source="<finishing>",
                          base_dir=SCEN_DIR)


def test_a_board_stopped_at_the_end_of_its_scenario_is_not_restarted_early() -> None:
    rec = Record()
    with SimBoard(finishing_scenario(), fast=True) as board, \
            daemon(make_config(), board.port, [rec]) as (d, out):
        assert board.wait_finished(20.0)
        t_end = time.monotonic()
        # The board says IDLE without having rebooted: the daemon leaves it alone for
        # restart_after_s (whoever stopped it, `run --sim`, stops the daemon meanwhile).
        while time.monotonic() < t_end + 0.8 * d.restart_after_s:
            assert d.n_handshakes == 1, rec.events
            time.sleep(0.02)
        sent = board.firmware.counters.samples_sent
        assert d.pipeline.counters.estimates == sent
    assert "exc" not in out


def test_stop_when_stops_the_daemon_before_it_restarts_a_finished_board() -> None:
    rec = Record()
    for _ in range(3):
        with SimBoard(finishing_scenario(1.0), fast=True) as board:
            with daemon(make_config(), board.port, [rec],
                        stop_when=board.finished.is_set) as (d, out):
                assert wait_for(lambda: "rc" in out or "exc" in out, 20.0)
            assert out.get("rc") == 0 and d.n_handshakes == 1
            assert d.pipeline.counters.estimates == board.firmware.counters.samples_sent
            assert not board.firmware.streaming


def test_run_sim_ends_with_the_scenario_and_never_restarts_the_board(
        tmp_path: Path) -> None:
    text = (SCEN_DIR / "paper_4_1_stationary.yaml").read_text()
    text = text.replace("duration_s: 10.0", "duration_s: 1.0").replace(
        "config: ../psn4.yaml", f"config: {PSN4}")
    scen = tmp_path / "short.yaml"
    scen.write_text(text + "\nboard:\n  at_end: stop\n")
    res = subprocess.run([sys.executable, "-m", "psn_daemon.cli.main", "-v", "run", "--config",
                          PSN4, "--sim", str(scen), "--status-line", "off", "--status-socket",
                          "none", "--sinks", ""], capture_output=True, text=True, timeout=120,
                         cwd=ROOT)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "scenario complete; stopping" in res.stderr
    assert "re-handshaking" not in res.stderr and res.stderr.count("connected to board") == 1


def test_sighup_reloads_a_changed_calibration_into_the_sensor_model(tmp_path: Path) -> None:
    src = Path(PSN4).read_text()
    path = tmp_path / "psn.yaml"
    path.write_text(src)
    rec = Record()
    with SimBoard(scenario(), fast=True) as board, \
            daemon(make_config(), board.port, [rec], config_path=path) as (d, out):
        assert wait_for(lambda: len(rec.rows) > 500)
        b1 = load_config(PSN4).sensors[1].beta[0]         # s2's gain as psn4 gives it
        b1_new = float(round(0.99 * b1))                 # a re-calibration 1 % off it
        assert d.pipeline.cfg.sensors[1].beta[0] == b1 and f"beta1: {b1}" in src
        path.write_text(src.replace(f"beta1: {b1}", f"beta1: {b1_new}")
                        + "\nstream:\n  destinations: [127.0.0.1:6001]\n")
        d.request_reload()
        assert wait_for(lambda: d.n_reloads == 1, 3.0)
        # The running filter uses the new eq. (1) gain of s2; the other sensors are unchanged.
        assert d.pipeline.cfg.sensors[1].beta[0] == b1_new
        assert d.pipeline.cfg.sensors[0] == load_config(PSN4).sensors[0]
        trk = d.pipeline.estimator.sup.track       # the running filter itself
        assert trk is not None and trk.ekf.cfg.sensors[1].beta[0] == b1_new
        assert rec.saw("filter tuning and the sensor model of s2 reloaded")
        # (board: too, since make_config() tuned the running one)
        assert rec.saw("stream changed in") and rec.saw("not applied until the daemon restarts")
        n = len(rec.rows)
        assert wait_for(lambda: len(rec.rows) > n + 300)
        # Other sensors (a renamed one) need a restart: refused, the running model kept.
        path.write_text(src.replace("name: s2", "name: s2b"))
        d.request_reload()
        assert wait_for(lambda: rec.saw("the sensors changed"), 3.0)
        assert d.n_reloads == 1 and d.pipeline.cfg.sensors[1].name == "s2"
    assert "exc" not in out
    assert sum(1 for r in rec.rows if r[3] & EstimateFlag.REINIT) == 1  # the state carried over


def test_the_demo_approach_holds_its_lock_on_the_simulated_board() -> None:
    """The README's demo (paper Sec. 4.3, through the board's electronics): once locked, the
    track is kept: an outer sensor reading little at the edge of its view, where eq. (1)'s
    angle law fails, does not lose it (at most the first lock at the edge of the range is
    dropped while the object approaches, and found again)."""
    text = (SCEN_DIR / "paper_4_3_sinusoid.yaml").read_text() + "\nboard:\n  at_end: hold\n"
    sc = loads_scenario(text, source="<4.3>", base_dir=SCEN_DIR)
    rec = Record()
    with SimBoard(sc, fast=True) as board, daemon(make_config(), board.port, [rec]) as (_, out):
        assert wait_for(lambda: len(rec.rows) > 15_000, 60.0)
    lost = [t for _, t in rec.events if "TRACKING -> LOST" in t]
    locks = [t for _, t in rec.events if "-> TRACKING" in t]
    assert locks and len(lost) <= 2, lost
    assert "exc" not in out
