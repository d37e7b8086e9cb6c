#!/usr/bin/env python3
"""Soak test: the daemon on the simulated board at 1 kHz for a long time, with a fault every
``--fault-every-s`` (default a minute) in turn: a corruption burst, a firmware stall, a USB
disconnect and reconnect, a board reboot, a burst of line garbage.

    tools/soak.py                     # one hour
    tools/soak.py --minutes 5         # five minutes, one fault of each kind
    tools/soak.py --minutes 2 --fault-every-s 20 --sample-every-s 20 --warmup-minutes 0.5

It runs ``psn-daemon run --sim`` as a child process (the board in its own process, on a pty,
streaming in real time), with the UDP controller stream as the only sink, and:

- samples the daemon process's RSS, open file descriptors and thread count from ``/proc``,
  and its status socket (health, counters), every ``--sample-every-s``, half way between faults;
- receives every datagram like a controller and counts estimates lost: by the datagram's
  ``index`` (version 2 of the stream; a datagram the daemon sent that never arrived) and by the
  board's sample clock ``t_board_us`` (a sample period with no estimate: the daemon never saw
  the sample, or its datagram was lost), each loss attributed to a fault's window or not;
- checks each fault recovers to health OK before the next one (the health each datagram
  carries; more than :data:`SILENT_S` without a datagram counts as not OK).

A fault's window runs from the fault to its nominal end plus :data:`SETTLE_S`, or to the end
of an outage (no datagrams) that began inside that span plus :data:`GRACE_S` if later; losses
outside every window fail the run, even while health still reports the fault (its WARN rules
look back over seconds).

Targets (exit code 1 if one is missed, 2 if the daemon could not be run):
RSS grows at most 5 MB after the warm-up (default 5 minutes); open fds and threads are the
same at every sample after the warm-up; 0 estimates lost outside the fault windows; every fault
recovers to OK; the daemon exits 0 on SIGTERM at the end.
``--markdown [PATH]`` writes the tables into their section of ``docs/benchmarks.md``.

``--realtime`` runs the daemon, its board and the receiver at ``SCHED_FIFO`` priority 20, as
the shipped systemd unit runs the daemon (it needs root or CAP_SYS_NICE). Without it, on a
machine busy with other work, the daemon can fall behind the board (the board's transmit buffer
overflows): the soak counts those losses too, as it should, but they say more about the
neighbours than about leaks or recovery.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from psn_daemon.client import EstimateClient, StreamFormatError  # noqa: E402
from psn_daemon.daemon.status_server import query  # noqa: E402
from psn_daemon.messages import Health  # noqa: E402
from psn_daemon.progress import progress, set_quiet  # noqa: E402

#: the fault kinds, in the order they are injected
KINDS = ("corrupt", "stall", "disconnect", "reboot", "garbage")
#: how long each fault lasts on the line, s (its nominal window before recovery)
NOMINAL_S = {"corrupt": 2.0, "stall": 0.5, "disconnect": 1.0, "reboot": 0.0, "garbage": 0.0}
#: a fault's window: its nominal length plus this long for the daemon to handle it (reconnect
#: backoff, re-handshake, the first estimate), s
SETTLE_S = 3.0
#: added to the end of an outage (no datagrams) that began inside a fault's window, s
GRACE_S = 1.0
RATE_HZ = 1000
#: no datagram for this long counts as a health change at the client (to SILENT), s
SILENT_S = 0.1
#: RSS may grow this much after the warm-up, MB
RSS_GROWTH_MB = 5.0

PSN4 = ROOT / "config" / "psn4.yaml"


@dataclass(frozen=True)
class Fault:
    kind: str
    at_s: float  # scenario time: s since the board's first START


def schedule(total_s: float, every_s: float) -> list[Fault]:
    """A fault every ``every_s``, half a period after each period starts, kinds in turn."""
    out = []
    i = 0
    while (i + 0.5) * every_s < total_s - every_s / 4:
        out.append(Fault(KINDS[i % len(KINDS)], round((i + 0.5) * every_s, 3)))
        i += 1
    return out


def scenario_yaml(faults: list[Fault], duration_s: float) -> str:
    """The scenario: psn4's world, an object swinging 8 mm at 0.5 Hz, the faults scheduled."""
    corrupt = [f"    - {{byte_rate: 1.0e-3, from_s: {f.at_s}, until_s: {f.at_s + NOMINAL_S['corrupt']}}}"
               for f in faults if f.kind == "corrupt"]
    stalls = [f"    - {{at_s: {f.at_s}, duration_ms: {NOMINAL_S['stall'] * 1000:g}, buffered: false}}"
              for f in faults if f.kind == "stall"]
    discs = [f"    - {{at_s: {f.at_s}, reconnect_after_s: {NOMINAL_S['disconnect']}}}"
             for f in faults if f.kind == "disconnect"]
    reboots = [f"    - {{at_s: {f.at_s}, resume: false}}" for f in faults if f.kind == "reboot"]
    garbage = [f"    - {{at_s: {f.at_s}, bytes: 2048}}" for f in faults if f.kind == "garbage"]
    lines = ["spec: psn-scenario/1", "name: soak", "description: soak test with rotating faults",
             f"config: {PSN4}", f"duration_s: {duration_s}", "seed: 16",
             "trajectory: {kind: sinusoid, start: [0.0, 80.0], amplitude: 8.0, frequency_hz: 0.5}",
             "board:", "  at_end: hold", "faults:", "  garbage_at_boot_bytes: 64"]
    for key, items in (("corrupt", corrupt), ("stalls", stalls), ("disconnects", discs),
                       ("reboots", reboots), ("garbage", garbage)):
        if items:
            lines += [f"  {key}:", *items]
    return "\n".join(lines) + "\n"


def config_yaml(udp_port: int) -> str:
    """psn4 with the controller stream to our receiver, and a quick reconnect."""
    return (PSN4.read_text() + f"\nstream:\n  destinations: [127.0.0.1:{udp_port}]\n"
            + "board:\n  reconnect_initial_s: 0.1\n  reconnect_max_s: 0.5\n")


# -- the receiver -----------------------------------------------------------------------------


@dataclass
class Receiver:
    """Reads every datagram in a thread; keeps only the events (gaps, health changes)."""

    client: EstimateClient
    period_us: float = 1e6 / RATE_HZ
    n: int = 0
    t_first: float | None = None       # monotonic s of the first datagram
    t_last: float = 0.0
    health_changes: list[tuple[float, str]] = field(default_factory=list)
    sample_gaps: list[tuple[float, int]] = field(default_factory=list)    # (t, samples missing)
    index_gaps: list[tuple[float, int]] = field(default_factory=list)     # (t, datagrams missing)
    format_errors: int = 0
    v1: bool = False
    _stop: threading.Event = field(default_factory=threading.Event)

    def run(self) -> None:
        prev_tb: int | None = None
        prev_idx: int | None = None
        health: str | None = None
        half = self.period_us / 2
        while not self._stop.is_set():
            try:
                est = self.client.recv(0.2)
            except StreamFormatError:
                self.format_errors += 1
                continue
            except TimeoutError:
                continue
            t = est.t_recv_ns * 1e-9
            if self.t_first is None:
                self.t_first = est.t_host_ns * 1e-9
            elif t - self.t_last > SILENT_S:  # an outage: no datagram says so, the silence does
                self.health_changes.append((self.t_last + SILENT_S, "SILENT"))
                health = "SILENT"
            self.t_last = t
            self.n += 1
            if est.index < 0:
                self.v1 = True
            elif prev_idx is not None and est.index > prev_idx + 1:
                self.index_gaps.append((t, est.index - prev_idx - 1))
            prev_idx = est.index if est.index >= 0 else None
            tb = est.t_board_us
            if prev_tb is not None and tb > prev_tb:
                missing = int((tb - prev_tb + half) // self.period_us) - 1
                if missing > 0:
                    self.sample_gaps.append((t, missing))
            prev_tb = tb  # a restarted board clock (reboot, re-plug) starts a new run
            h = est.health.name if isinstance(est.health, Health) else str(est.health)
            if h != health:
                self.health_changes.append((t, h))
                health = h

    def stop(self) -> None:
        self._stop.set()


class StatusPoller:
    """Asks the status socket twice a second; keeps each change of (health, reasons)."""

    def __init__(self, path: str, period_s: float = 0.5) -> None:
        self.path = path
        self.period_s = period_s
        self.changes: list[tuple[float, str, str]] = []  # (monotonic s, health, reasons)
        self._stop = threading.Event()

    def run(self) -> None:
        last: tuple[str, str] | None = None
        while not self._stop.wait(self.period_s):
            try:
                doc = query(self.path, timeout_s=1.0)
            except (OSError, ValueError):
                continue
            cur = (str(doc.get("health")), "; ".join(doc.get("reasons") or []))
            if cur != last:
                self.changes.append((time.monotonic(), *cur))
                last = cur

    def stop(self) -> None:
        self._stop.set()


# -- /proc ------------------------------------------------------------------------------------


def proc_sample(pid: int) -> dict[str, float]:
    """RSS (MB), open fds and threads of ``pid``."""
    status = Path(f"/proc/{pid}/status").read_text()
    fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
    return {"rss_mb": int(fields["VmRSS"].split()[0]) / 1024.0,
            "fds": len(os.listdir(f"/proc/{pid}/fd")),
            "threads": int(fields["Threads"])}


# -- the run ----------------------------------------------------------------------------------


@dataclass
class FaultResult:
    fault: Fault
    t_mono: float
    recovered_s: float | None   # s from the fault to OK for good (None: never)
    left_ok: bool               # health left OK at all
    lost_in_window: int
    window_s: float
    reasons: str = ""           # what the status socket gave as reasons while not OK


@dataclass
class Report:
    samples: list[dict[str, Any]]
    faults: list[FaultResult]
    lost_outside: int
    lost_outside_at: list[float]
    datagrams_lost_outside: int
    received: int
    exit_code: int | None
    warmup_s: float
    v1: bool
    checks: list[tuple[str, bool, str]]

    @property
    def ok(self) -> bool:
        return all(ok for _, ok, _ in self.checks)


def analyse(rx: Receiver, faults: list[Fault], samples: list[dict[str, Any]], warmup_s: float,
            exit_code: int | None, end_mono: float,
            status_changes: list[tuple[float, str, str]] | None = None) -> Report:
    t0 = rx.t_first or 0.0
    changes = rx.health_changes
    results: list[FaultResult] = []
    windows: list[tuple[float, float]] = []
    for i, f in enumerate(faults):
        start = t0 + f.at_s
        nxt = t0 + faults[i + 1].at_s if i + 1 < len(faults) else end_mono
        # health at the fault, and its changes until the next fault
        before = [h for t, h in changes if t < start]
        h = before[-1] if before else "OK"
        left_ok = False
        recovered: float | None = 0.0 if h == "OK" else None
        for t, hh in changes:
            if start <= t < nxt:
                if hh != "OK":
                    left_ok = True
                    recovered = None
                elif recovered is None:
                    recovered = t - start
        end = start + NOMINAL_S[f.kind] + SETTLE_S
        silent = [t for t, hh in changes if start <= t < end and hh == "SILENT"]
        if silent:  # the outage lasts until the next datagram, whenever that is
            back = next((t for t, hh in changes if t > silent[-1] and hh != "SILENT"), nxt)
            end = max(end, back + GRACE_S)
        windows.append((start - 0.05, end))
        lost = sum(n for t, n in rx.sample_gaps if start - 0.05 <= t < end)
        why = dict.fromkeys(f"{h}: {r}" for t, h, r in status_changes or ()
                            if start <= t < nxt and h != "OK")
        results.append(FaultResult(f, start, recovered, left_ok, lost, end - start,
                                   " | ".join(why)))

    def outside(t: float) -> bool:
        return not any(a <= t < b for a, b in windows)

    out_gaps = [(t, n) for t, n in rx.sample_gaps if outside(t)]
    lost_out = sum(n for _, n in out_gaps)
    dgram_out = sum(n for t, n in rx.index_gaps if outside(t))
    checks: list[tuple[str, bool, str]] = []
    post = [s for s in samples if s["t_s"] >= warmup_s - 1e-6]
    if post:
        base = post[0]
        growth = max(s["rss_mb"] for s in post) - base["rss_mb"]
        checks.append(("RSS growth after warm-up", growth <= RSS_GROWTH_MB,
                       f"{growth:+.2f} MB (limit {RSS_GROWTH_MB:g})"))
        fds = sorted({s["fds"] for s in post})
        checks.append(("open fds flat", len(fds) == 1, "values " + ", ".join(map(str, fds))))
        th = sorted({s["threads"] for s in post})
        checks.append(("threads flat", len(th) == 1, "values " + ", ".join(map(str, th))))
    else:
        checks.append(("samples after warm-up", False, "none: run longer than --warmup-minutes"))
    checks.append(("estimates lost outside fault windows", lost_out == 0 and dgram_out == 0,
                   f"{lost_out} by board sample clock, {dgram_out} datagrams by index"
                   + (" (stream version 1: no index)" if rx.v1 else "")))
    bad = [r for r in results if r.recovered_s is None]
    checks.append(("every fault recovers to OK", not bad and bool(results),
                   f"{len(results) - len(bad)}/{len(results)}"
                   + (": not " + ", ".join(f"{r.fault.kind}@{r.fault.at_s:g}s" for r in bad)
                      if bad else "")))
    checks.append(("stream well-formed", rx.format_errors == 0, f"{rx.format_errors} bad datagrams"))
    checks.append(("daemon exits 0 on SIGTERM", exit_code == 0, f"exit code {exit_code}"))
    return Report(samples, results, lost_out, [t - t0 for t, _ in out_gaps], dgram_out, rx.n,
                  exit_code, warmup_s, rx.v1, checks)


def set_realtime(priority: int = 20) -> None:
    """SCHED_FIFO for this thread and so for the threads and processes it starts from now on.

    :raises OSError: not permitted (needs root or CAP_SYS_NICE, and an RT budget in its cgroup).
    """
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))


def run_soak(minutes: float, fault_every_s: float, sample_every_s: float, warmup_s: float,
             verbose: bool = False, realtime: bool = False) -> Report:
    total_s = minutes * 60.0
    if realtime:
        try:
            set_realtime()
        except OSError as exc:
            raise RuntimeError(f"--realtime: SCHED_FIFO is not permitted here ({exc.strerror}); "
                               "run as root, or without --realtime") from exc
    faults = schedule(total_s, fault_every_s)
    tmp = Path(tempfile.mkdtemp(prefix="psn-soak-"))
    client = EstimateClient(port=0)
    (tmp / "psn.yaml").write_text(config_yaml(client.port))
    (tmp / "soak.yaml").write_text(scenario_yaml(faults, total_s + 60.0))
    status = str(tmp / "status.sock")
    cmd = [sys.executable, "-m", "psn_daemon.cli.main", "run", "--config", str(tmp / "psn.yaml"),
           "--sim", str(tmp / "soak.yaml"), "--sim-link", str(tmp / "pty"), "--sim-keep-running",
           "--status-socket", status, "--status-line", "off", "--sinks", "udp_stream"]
    log = open(tmp / "daemon.log", "w")  # noqa: SIM115 - closed below, after the process
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL)
    rx = Receiver(client)
    th = threading.Thread(target=rx.run, name="soak-receiver", daemon=True)
    th.start()
    poller = StatusPoller(status)
    pth = threading.Thread(target=poller.run, name="soak-status", daemon=True)
    pth.start()
    samples: list[dict[str, Any]] = []
    exit_code: int | None = None
    # On a terminal (and without --verbose's lines): seconds soaked, rate and time left.
    bar = progress(total_s, desc="soak", unit="s", unit_scale=True, quiet=True if verbose else None)
    shown_s = 0.0
    try:
        deadline = time.monotonic() + 60.0
        while rx.t_first is None:
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("the daemon did not start streaming; its log:\n"
                                   + (tmp / "daemon.log").read_text()[-3000:])
            time.sleep(0.05)
        t0 = rx.t_first
        k = 1
        while True:  # with one sample per fault period, half way between two faults
            t_next = t0 + k * sample_every_s
            if t_next - t0 > total_s + 1e-6:
                break
            while (dt := t_next - time.monotonic()) > 0:
                time.sleep(min(dt, 1.0))
                done_s = min(time.monotonic() - t0, total_s)
                bar.update(done_s - shown_s)
                shown_s = done_s
                if proc.poll() is not None:
                    raise RuntimeError(f"the daemon exited early (code {proc.returncode}); "
                                       "its log:\n" + (tmp / "daemon.log").read_text()[-3000:])
            s: dict[str, Any] = {"t_s": time.monotonic() - t0, **proc_sample(proc.pid)}
            try:
                doc = query(status, timeout_s=2.0)
                c = doc.get("counters", {})
                s.update(health=doc.get("health"), link=doc.get("link"),
                         estimates=c.get("estimates"), lost_frames=c.get("lost_frames"),
                         crc_errors=c.get("crc_errors"), reinits=c.get("reinits"),
                         connects=doc.get("connects"))
            except (OSError, ValueError) as exc:
                s.update(health=f"no answer ({exc})")
            s["received"] = rx.n
            samples.append(s)
            if verbose:
                print(format_sample(s), flush=True)
            k += 1
        end_mono = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        exit_code = proc.wait(20)
    finally:
        bar.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        time.sleep(0.3)
        rx.stop()
        poller.stop()
        th.join(2.0)
        pth.join(2.0)
        client.close()
        log.close()
    return analyse(rx, faults, samples, warmup_s, exit_code, end_mono, poller.changes)


# -- output -----------------------------------------------------------------------------------


def _table(header: list[str], rows: list[list[str]], left_last: bool = False) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h)
              for i, h in enumerate(header)]

    def line(cells: list[str]) -> str:
        out = [c.rjust(w) for c, w in zip(cells, widths, strict=True)]
        if left_last:
            out[-1] = cells[-1]
        return "  ".join(out)

    return "\n".join([line(header)] + [line(r) for r in rows])


SAMPLE_HEADER = ["t (min)", "RSS (MB)", "dRSS", "fds", "threads", "health", "estimates",
                 "received", "lost frames", "CRC errors", "connects"]


def sample_rows(samples: list[dict[str, Any]]) -> list[list[str]]:
    base = samples[0]["rss_mb"] if samples else 0.0
    return [[f"{s['t_s'] / 60:.2f}", f"{s['rss_mb']:.1f}", f"{s['rss_mb'] - base:+.1f}",
             str(s["fds"]), str(s["threads"]), str(s.get("health")), str(s.get("estimates")),
             str(s["received"]), str(s.get("lost_frames")), str(s.get("crc_errors")),
             str(s.get("connects"))] for s in samples]


def format_sample(s: dict[str, Any]) -> str:
    return "  ".join(f"{h}={v}" for h, v in zip(SAMPLE_HEADER, sample_rows([s])[0], strict=True))


FAULT_HEADER = ["#", "fault", "at (s)", "left OK", "OK again after (s)", "lost in window",
                "window (s)", "status while not OK"]


def fault_rows(faults: list[FaultResult]) -> list[list[str]]:
    return [[str(i + 1), r.fault.kind, f"{r.fault.at_s:g}", "yes" if r.left_ok else "no",
             "never" if r.recovered_s is None else f"{r.recovered_s:.2f}",
             str(r.lost_in_window), f"{r.window_s:.1f}",
             (r.reasons[:77] + "...") if len(r.reasons) > 80 else r.reasons or "-"]
            for i, r in enumerate(faults)]


def render(rep: Report) -> str:
    out = ["Process samples (the daemon):", _table(SAMPLE_HEADER, sample_rows(rep.samples)), "",
           "Faults:", _table(FAULT_HEADER, fault_rows(rep.faults), left_last=True), "",
           f"datagrams received: {rep.received}; estimates lost outside fault windows: "
           f"{rep.lost_outside}" + (f" at {', '.join(f'{t:.1f}' for t in rep.lost_outside_at[:10])} s"
                                    if rep.lost_outside_at else ""), ""]
    for name, ok, detail in rep.checks:
        out.append(f"{'PASS' if ok else 'FAIL'}  {name}: {detail}")
    out.append("soak: " + ("all targets met" if rep.ok else "TARGETS MISSED"))
    return "\n".join(out)


def render_markdown(rep: Report) -> str:
    from psn_daemon.report_markdown import table

    lines = [table(SAMPLE_HEADER, sample_rows(rep.samples), "r" * len(SAMPLE_HEADER)), "",
             table(FAULT_HEADER, fault_rows(rep.faults), "rlrlrrrl"), "",
             f"Datagrams received: {rep.received}; estimates lost outside fault windows: "
             f"{rep.lost_outside}.", ""]
    lines += [f"- {'PASS' if ok else 'FAIL'} {name}: {detail}" for name, ok, detail in rep.checks]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=60.0, help="length of the run (default 60)")
    ap.add_argument("--fault-every-s", type=float, default=60.0,
                    help="one fault per this many seconds, kinds in turn (default 60)")
    ap.add_argument("--sample-every-s", type=float, default=None,
                    help="process/status sample period, s (default: --fault-every-s)")
    ap.add_argument("--warmup-minutes", type=float, default=5.0,
                    help="RSS growth, fd and thread counts are judged from this time on "
                         "(default 5; at most half the run)")
    ap.add_argument("--json", type=Path, default=None, help="also write the report as JSON here")
    ap.add_argument("--markdown", nargs="?", const="", default=None, metavar="PATH",
                    help="write the tables into their section of docs/benchmarks.md (or PATH)")
    ap.add_argument("--realtime", action="store_true",
                    help="run the daemon (and board, receiver) at SCHED_FIFO 20, as the systemd "
                         "unit does; needs root or CAP_SYS_NICE")
    ap.add_argument("-v", "--verbose", action="store_true", help="print each sample as taken")
    ap.add_argument("-q", "--quiet", action="store_true", help="no progress bar on a terminal")
    a = ap.parse_args(argv)
    set_quiet(a.quiet)
    every = a.fault_every_s
    sample_every = a.sample_every_s or every
    warmup_s = min(a.warmup_minutes * 60.0, a.minutes * 30.0)
    if a.minutes * 60.0 < every:
        ap.error("--minutes must cover at least one --fault-every-s")
    print(f"soak: {a.minutes:g} min at {RATE_HZ} Hz, a fault every {every:g} s "
          f"({', '.join(KINDS)}), samples every {sample_every:g} s"
          + (", SCHED_FIFO 20" if a.realtime else ""), flush=True)
    try:
        rep = run_soak(a.minutes, every, sample_every, warmup_s, verbose=a.verbose,
                       realtime=a.realtime)
    except (RuntimeError, OSError, subprocess.TimeoutExpired) as exc:
        print(f"soak: could not run the daemon: {exc}", file=sys.stderr)
        return 2
    print(render(rep))
    if a.json is not None:
        a.json.write_text(json.dumps({
            "samples": rep.samples, "checks": rep.checks, "received": rep.received,
            "lost_outside": rep.lost_outside,
            "faults": [{"kind": r.fault.kind, "at_s": r.fault.at_s, "recovered_s": r.recovered_s,
                        "left_ok": r.left_ok, "lost_in_window": r.lost_in_window,
                        "status_while_not_ok": r.reasons}
                       for r in rep.faults]}, indent=1))
    if a.markdown is not None:
        from psn_daemon.report_markdown import write_benchmark

        title = (f"Soak: {a.minutes:g} min at {RATE_HZ} Hz, a fault every {every:g} s"
                 + (", SCHED_FIFO" if a.realtime else ""))
        path = write_benchmark("soak", title, render_markdown(rep), a.markdown or None)
        print(f"soak: wrote {path}")
    return 0 if rep.ok else 1


if __name__ == "__main__":
    sys.exit(main())
