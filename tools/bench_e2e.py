#!/usr/bin/env python3
"""End-to-end benchmark: simulated board → pty → ``psn-daemon run`` → UDP → ``psn_daemon.client``.

What runs where (every time is ``CLOCK_MONOTONIC``, which all processes on the host share):

- this process: the simulated board (:class:`psn_daemon.sim.board.SimBoard`, real-time pacing)
  in a thread. Its pty writes are tapped: each chunk the board writes is timestamped just
  before the write and written, in the same instant, to a second pty (the **baseline**); the
  order of the two writes alternates so that neither side is favoured.
- ``psn-daemon run --config C --port <board pty>`` in its own process, streaming to
- a client process (``EstimateClient``) that records each estimate's seq and receive time, and
- a baseline reader process that reads the second pty through the daemon's own ``open_link``
  (pyserial) and timestamps every read: the latency of a bare pty read of the same frames.

Measured over the window (after a warm-up): frames the board wrote vs estimates the client got
(drops), latency board-write → client-receive (median, p99) vs board-write → bare read, the
difference of the medians (the daemon's added latency: decode, EKF, UDP), and the daemon's CPU
share (``utime + stime`` from ``/proc/<pid>/stat`` over the window / wall time).
Targets: zero drops, median added latency ≤ 150 µs, CPU ≤ 20 % of a core at 1 kHz with
4 sensors. ``--rerun`` adds a run with the rerun view on (the config's ``rerun:`` section: the
daemon starts ``psn-daemon view`` as its child process, which subscribes to the daemon's Zenoh
publications and records an ``.rrd``), ``--record`` one with the MCAP recorder on, each back to
back with the plain one, and reports the daemon's loop p50/p99 (from its status socket), the
e2e latency and the CPU of both (the view process's CPU apart).

``--rounds N`` repeats the phases in rotating order and compares the medians over the rounds.
The verdict on a sink's loop p99 ratio comes with its 90 % bootstrap interval over the paired
rounds (:func:`ratio_interval`): **ok** only when the whole interval is within 1.10,
**MISSED** when it is all beyond, and *undecided* when the host's noise leaves it spanning the
target. On a shared host one round's p99 moves with the host's load, so a few rounds rarely
decide; more rounds narrow the interval (docs/benchmarks.md shows the interval of a run with
its round count).

``--control`` (with ``--rerun``) adds a third phase, the control: the view off, and a process
that does nothing but burn the CPU share the view process used (measured in the view phase),
with the view's duty cycle (its batch period) and its scheduling (a plain process, as the
daemon starts the view). On a machine whose cores slow each other down (a shared 2-vCPU VM)
this shows how much of the view's effect on the loop any work beside the loop has, whatever
the work.

Usage::

    tools/bench_e2e.py                         # 1 kHz, 4 sensors, 60 s
    tools/bench_e2e.py --duration 10 --big     # 500 Hz, 64 sensors
    tools/bench_e2e.py --duration 20 --all     # both modes
    tools/bench_e2e.py --duration 20 --rerun   # the rerun view off, then on
    tools/bench_e2e.py --duration 4 --rounds 30 --rerun  # off/on alternated, medians compared
    tools/bench_e2e.py --duration 4 --rounds 8 --rerun --rt 50   # the same at SCHED_FIFO, as
                                               # config/psn-daemon.service runs the daemon
    tools/bench_e2e.py --duration 4 --rounds 8 --rerun --control # and the CPU-share control
    tools/bench_e2e.py --duration 4 --rounds 8 --rerun --control memory   # memory-bound control
    tools/bench_e2e.py --config my.yaml        # another 4-sensor config (e.g. another filter)
    tools/bench_e2e.py --pool a.json b.json    # other --json runs of the same code, pooled
    tools/bench_e2e.py --duration 10 --markdown  # also write the table into docs/benchmarks.md

On a terminal a progress bar counts the phase runs (rate and time left), updated between runs;
``--quiet`` switches it off, and ``--verbose`` too (the daemon's log goes to the terminal).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import pty
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tty
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from psn_daemon.progress import progress, set_quiet  # noqa: E402
from psn_daemon.report_markdown import BENCHMARKS_PAGE  # noqa: E402

log = logging.getLogger("bench_e2e")

#: targets at 1 kHz with 4 sensors: the daemon's added median latency, µs, and its CPU share
TARGET_ADDED_US = 150.0
TARGET_CPU = 0.20
#: an observer (the rerun view, the recorder) moves the loop's p99 by at most 10 %
TARGET_SINK_P99 = 1.10
#: the loop drains a backlog at least this many times the board's rate
TARGET_CATCHUP = 3.0
#: an estimate is caught up when its lag is within this of the lag before the stall, ms
CAUGHT_LAG_MS = 2.0
#: seconds of streaming before the measurement window opens (imports, handshake, caches)
WARMUP_S = 2.0
#: seconds after the window for the last estimates to arrive
TAIL_S = 0.5


# -- helper processes -------------------------------------------------------------------------

def _role_client(out: str) -> None:
    """Receive estimates until SIGTERM; save seq, receive/host/send times (ns), board time
    (µs)."""
    from psn_daemon.client import EstimateClient

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    rows: list[tuple[int, int, int, int, int]] = []
    with EstimateClient(port=0) as c:
        print(c.port, flush=True)
        while not stop.is_set():
            try:
                e = c.recv(timeout_s=0.05)
            except TimeoutError:
                continue
            rows.append((e.seq, e.t_recv_ns, e.t_host_ns, e.t_send_ns, e.t_board_us))
    arr = np.array(rows, dtype=np.int64).reshape(-1, 5)
    np.save(out, arr)


def _role_reader(path: str, out: str) -> None:
    """Read the baseline pty like the daemon does (its Link), timestamp each read; save them."""
    from psn_daemon.link import open_link

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    chunks: list[tuple[int, bytes]] = []
    link = open_link(path)
    print("ready", flush=True)
    now = time.monotonic_ns
    from psn_daemon.errors import LinkIOError
    while not stop.is_set():
        try:
            data = link.read(0.02)
        except LinkIOError:  # the bench closed the pty
            break
        if data:
            chunks.append((now(), data))
    link.close()
    times = np.array([t for t, _ in chunks], dtype=np.int64)
    lens = np.array([len(d) for _, d in chunks], dtype=np.int64)
    np.savez(out, times=times, lens=lens, data=np.frombuffer(b"".join(d for _, d in chunks),
                                                             dtype=np.uint8))


def _role_burner(share: float, period_s: float, kind: str = "python") -> None:
    """The control's load: ``share`` of one CPU, burnt in one burst per ``period_s`` (as the
    view process writes a batch), scheduled as the view is (a plain process on any CPU).
    ``kind``: ``python`` (interpreter arithmetic: CPU only) or ``memory`` (a numpy multiply
    over 16 MiB, far beyond the L2 cache: CPU and memory traffic)."""
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    big = np.ones(2 << 20) if kind == "memory" else None
    print("ready", flush=True)
    k = 0
    while not stop.is_set():
        t_next = time.monotonic() + period_s
        end = time.thread_time() + share * period_s
        while time.thread_time() < end:
            if big is not None:
                part = big[(k % 16) << 17:((k % 16) + 1) << 17]   # 1 MiB at a time
                part *= 1.0000001
                k += 1
            else:
                for i in range(100):
                    k += i * 3
        stop.wait(max(0.0, t_next - time.monotonic()))


# -- frame bookkeeping ------------------------------------------------------------------------

def samples_times(chunks: list[tuple[int, bytes]]) -> dict[int, int]:
    """seq -> time of the chunk that completed each SAMPLES frame (first occurrence)."""
    from firmware_protocol import StreamDecoder
    from firmware_protocol.messages import Samples

    dec = StreamDecoder()
    out: dict[int, int] = {}
    for t, data in chunks:
        for fr in dec.feed(data):
            if type(fr.msg) is Samples:
                out.setdefault(fr.seq, t)
    return out


class Tap:
    """Wraps the board's pty write: timestamps each chunk and mirrors it to the baseline pty.

    The two writes alternate in order. When the baseline goes first it gets the whole chunk,
    and the part the daemon's pty did not take (the board offers it again at the front of its
    next write) is not mirrored twice.
    """

    def __init__(self, board: Any, baseline_fd: int) -> None:
        self.daemon_writes: list[tuple[int, bytes]] = []
        self.baseline_writes: list[tuple[int, bytes]] = []
        self._fd = baseline_fd
        self._orig = board.transport.write
        self._flip = False
        self._ahead = 0  # bytes mirrored to the baseline but not yet taken by the daemon's pty
        board.transport.write = self.write

    def _mirror(self, data: bytes) -> None:
        t = time.monotonic_ns()
        view = memoryview(data)
        while view:
            view = view[os.write(self._fd, view):]
        self.baseline_writes.append((t, data))

    def write(self, data: Any) -> int:
        chunk = bytes(data)
        self._flip = not self._flip
        mirrored = self._ahead
        if self._flip and len(chunk) > mirrored:
            self._mirror(chunk[mirrored:])
            mirrored = len(chunk)
        t = time.monotonic_ns()
        n = self._orig(data)
        self.daemon_writes.append((t, chunk[:n]))
        if n > mirrored:
            self._mirror(chunk[mirrored:n])
            mirrored = n
        self._ahead = max(0, mirrored - n)
        return n


# -- setup --------------------------------------------------------------------------------------

def write_config(tmp: Path, sensors: int, rate_hz: int, stream_port: int,
                 extra_yaml: str = "", base: Path | None = None) -> Path:
    """A config for ``sensors`` sensors (``base``, default psn4.yaml, for 4; a fan layout
    otherwise)."""
    if sensors == 4:
        text = (base or ROOT / "config" / "psn4.yaml").read_text()
    else:
        from psn_daemon.model.layouts import fan_config
        text = fan_config(sensors, filter_overrides={"rate_hz": float(rate_hz)}).text
    text += (f"\nboard:\n  rate_hz: {rate_hz}\n"
             f"stream:\n  destinations: [127.0.0.1:{stream_port}]\n{extra_yaml}")
    p = tmp / f"bench-{sensors}.yaml"
    p.write_text(text)
    return p


def write_scenario(tmp: Path, config: Path, duration_s: float, sensors: int, rate_hz: int,
                   tx_buffer_bytes: int | None = None) -> Path:
    # The mux must fit a sweep of all channels into one period.
    slot_us = min(50.0, 0.8e6 / rate_hz / sensors)
    text = f"""spec: psn-scenario/1
name: bench_e2e
description: end-to-end benchmark ({sensors} sensors at {rate_hz} Hz)
config: {config}
duration_s: {duration_s}
seed: 6
trajectory:
  kind: stationary
  q1: 2.0
  q2: 70.0
reflectance:
  kind: constant
  value: 1.0
truth:
  kind: eq1
  noise_rms_mv: 1.0
  adc_lsb_mv: 0.25
board:
  max_rate_hz: {int(1e6 / (sensors * slot_us))}
  electronics:
    mux_slot_us: {slot_us:g}
"""
    if tx_buffer_bytes is not None:  # --catchup: the board holds the daemon's whole backlog
        text += f"  tx_buffer_bytes: {tx_buffer_bytes}\n"
    p = tmp / f"bench-{sensors}.scenario.yaml"
    p.write_text(text)
    return p


def _stat(pid: int | str) -> list[str]:
    """The fields of ``/proc/<pid>/stat`` after the command name (state first)."""
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()


def _cpu_s(fields: list[str]) -> float:
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def proc_cpu_s(pid: int) -> float:
    """utime + stime of a process, s."""
    return _cpu_s(_stat(pid))


def children_cpu_s(pid: int) -> float:
    """utime + stime of the processes whose parent is ``pid`` (the daemon's view process), s."""
    total = 0.0
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            fields = _stat(d)
        except OSError:
            continue
        if int(fields[1]) == pid:
            total += _cpu_s(fields)
    return total


def query_status(path: str, timeout_s: float = 2.0) -> dict[str, Any] | None:
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(timeout_s)
            s.connect(path)
            buf = b""
            while chunk := s.recv(65536):
                buf += chunk
        return json.loads(buf)  # type: ignore[no-any-return]
    except (OSError, ValueError):
        return None


@dataclass(frozen=True)
class Result:
    """One measured run. Latencies in µs, CPU as a fraction of one core."""

    label: str
    sensors: int
    rate_hz: int
    window_s: float
    written: int
    received: int
    dropped: int
    board_dropped_tx: int
    lat_med_us: float
    lat_p99_us: float
    base_med_us: float
    base_p99_us: float
    added_med_us: float
    read_med_us: float
    proc_med_us: float
    inproc_med_us: float
    inproc_p99_us: float
    cpu: float
    loop_p50_us: float | None
    loop_p99_us: float | None
    #: CPU of the daemon's child processes (the view), fraction of one core
    helpers_cpu: float = 0.0
    #: the control's load process: the CPU share it was told to burn (0: no control load)
    control_cpu: float = 0.0
    #: --catchup: the daemon's stall, s, and its drain rate after it (estimates/s), how many
    #: estimates it drained until caught up and in how long, s (see :func:`catchup`)
    stall_s: float = 0.0
    catchup_hz: float = math.nan
    catchup_n: int = 0
    catchup_s: float = math.nan

    def lines(self) -> list[str]:
        loop = ("" if self.loop_p99_us is None else
                f"   daemon loop (status socket): p50 {self.loop_p50_us:.1f} µs, "
                f"p99 {self.loop_p99_us:.1f} µs")
        ok = (self.dropped == 0, self.added_med_us <= TARGET_ADDED_US, self.cpu <= TARGET_CPU)
        mark = ["ok" if o else "MISSED" for o in ok]
        out = [
            f"[{self.label}] {self.sensors} sensors at {self.rate_hz} Hz, window {self.window_s:.1f} s",
            f"   frames written {self.written}, estimates received {self.received}, "
            f"dropped {self.dropped} ({mark[0]}); board tx drops {self.board_dropped_tx}",
            f"   board write -> client estimate: median {self.lat_med_us:.1f} µs, "
            f"p99 {self.lat_p99_us:.1f} µs",
            f"   board write -> bare pty read (baseline): median {self.base_med_us:.1f} µs, "
            f"p99 {self.base_p99_us:.1f} µs",
            f"   added by the daemon (median - median): {self.added_med_us:.1f} µs "
            f"(target <= {TARGET_ADDED_US:g}: {mark[1]}); of which its pty read "
            f"{self.read_med_us:.1f} µs, read -> send {self.proc_med_us:.1f} µs (medians)",
            f"   daemon read -> client receive (in-daemon + UDP): median {self.inproc_med_us:.1f} µs,"
            f" p99 {self.inproc_p99_us:.1f} µs",
            f"   daemon CPU: {100 * self.cpu:.1f} % of one core (target <= "
            f"{100 * TARGET_CPU:g} %: {mark[2]})"
            + (f"; its view process {100 * self.helpers_cpu:.1f} %" if self.helpers_cpu
               else "")
            + (f"; control load burning {100 * self.control_cpu:.1f} %" if self.control_cpu
               else ""),
        ]
        if loop:
            out.append(loop)
        if self.stall_s:
            ratio = self.catchup_hz / self.rate_hz
            out.append(f"   catch-up after a {self.stall_s:g} s stall of the daemon: "
                       f"{self.catchup_n} estimates in {self.catchup_s:.3f} s = "
                       f"{self.catchup_hz:.0f}/s, {ratio:.2f}x the board's {self.rate_hz} Hz "
                       f"(target >= {TARGET_CATCHUP:g}x: {'ok' if ratio >= TARGET_CATCHUP else 'MISSED'})")
        return out


def median_result(rs: list[Result]) -> Result:
    """Field-wise median of the rounds of one phase (counts summed)."""
    if len(rs) == 1:
        return rs[0]
    out: dict[str, Any] = {}
    for f in dataclasses.fields(Result):
        vals = [getattr(r, f.name) for r in rs]
        if f.name in ("label", "sensors", "rate_hz"):
            out[f.name] = vals[0]
        elif f.name in ("window_s", "written", "received", "dropped", "board_dropped_tx"):
            out[f.name] = sum(vals)
        else:
            vv = [v for v in vals if v is not None]
            out[f.name] = float(np.median(vv)) if vv else None
    return Result(**out)


#: Bootstrap resamples behind :func:`ratio_interval`, and the interval's coverage.
BOOTSTRAP_N = 4000
INTERVAL = 0.90


def ratio_interval(base: list[float], other: list[float], seed: int = 0
                   ) -> tuple[float, float, float]:
    """The ratio of the medians ``median(other) / median(base)`` and its 90 % bootstrap
    interval, resampling the rounds in pairs (round k of both phases ran back to back, under
    the same load on the host, so a pair is kept together).

    Why an interval: on a shared host one round's p99 moves several-fold when the host is busy
    (the baseline's pty reads show the same bursts), so a point ratio of a few rounds is as
    much the host's as the sink's. Fixed seed: the same rounds give the same verdict.

    :raises ValueError: for no rounds, or lists of different lengths.
    """
    return pooled_interval([(base, other)], seed)


def pooled_interval(runs: list[tuple[list[float], list[float]]], seed: int = 0
                    ) -> tuple[float, float, float]:
    """:func:`ratio_interval` over several runs (``(base, other)`` rounds each) of the same
    code: the geometric mean of the runs' ratios of medians, weighted by their rounds, and its
    90 % bootstrap interval, resampling each run's pairs within the run. Each run keeps its own
    baseline, so runs made while the host was in different states (a quiet host in one, a busy
    one in the next) are not mixed into one median. One run: exactly :func:`ratio_interval`.

    :raises ValueError: for no runs, a run without rounds, or lists of different lengths.
    """
    if not runs:
        raise ValueError("need at least one run")
    total = 0
    parts = []
    for base, other in runs:
        if not base or len(base) != len(other):
            raise ValueError(f"need paired rounds, got {len(base)} and {len(other)}")
        parts.append((np.asarray(base, dtype=float), np.asarray(other, dtype=float)))
        total += len(base)
    weights = [len(b) / total for b, _ in parts]
    log_ratios = [math.log(np.median(o) / np.median(b)) for b, o in parts]
    point = math.exp(sum(w * r for w, r in zip(weights, log_ratios, strict=True)))
    if all(len(b) < 2 for b, _ in parts):
        return point, point, point
    rng = np.random.default_rng(seed)
    logs = np.zeros(BOOTSTRAP_N)
    for (b, o), w, r in zip(parts, weights, log_ratios, strict=True):
        if len(b) < 2:              # one round: its point, in every resample
            logs += w * r
            continue
        idx = rng.integers(0, len(b), size=(BOOTSTRAP_N, len(b)))
        logs += w * np.log(np.median(o[idx], axis=1) / np.median(b[idx], axis=1))
    ratios = np.exp(logs)
    if len(parts) == 1:     # the plain ratio, bit for bit, for one run
        b, o = parts[0]
        point = float(np.median(o) / np.median(b))
    tail = 100 * (1 - INTERVAL) / 2
    return point, float(np.percentile(ratios, tail)), float(np.percentile(ratios, 100 - tail))


def pool_files(paths: list[Path], other_suffix: str = "+view") -> str:
    """The report of ``--pool``: each ``--json`` file's loop p99 ratio (the phase labelled
    ``<mode><other_suffix>`` against ``<mode>``) and the pooled one, with verdicts.

    :raises ValueError: for a file that is not a ``--json`` result with such phases.
    """
    runs: list[tuple[list[float], list[float]]] = []
    lines = []
    for path in paths:
        try:
            rounds = json.loads(path.read_text())["rounds"]
            byl: dict[str, list[Result]] = {}
            for d in rounds:
                res = Result(**d)
                byl.setdefault(res.label, []).append(res)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"{path}: not a tools/bench_e2e.py --json result ({exc})") from exc
        others = [lab for lab in byl if lab.endswith(other_suffix)]
        if not others or others[0].removesuffix(other_suffix) not in byl:
            raise ValueError(f"{path}: no {other_suffix} phase with its base phase")
        pairs = paired_p99(byl[others[0].removesuffix(other_suffix)], byl[others[0]])
        if not pairs:
            raise ValueError(f"{path}: no round with the loop's p99 in both phases")
        run = ([p[0] for p in pairs], [p[1] for p in pairs])
        runs.append(run)
        point, lo, hi = ratio_interval(*run)
        lines.append(f"{path}: {len(pairs)} rounds, loop p99 ratio {point:.3f} ({lo:.3f}-{hi:.3f}):"
                     f" {verdict(point, lo, hi)}")
    point, lo, hi = pooled_interval(runs)
    lines.append(f"pooled, {sum(len(r[0]) for r in runs)} rounds of {len(runs)} runs: loop p99 "
                 f"ratio {point:.3f} ({100 * INTERVAL:.0f} % interval {lo:.3f}-{hi:.3f}; target "
                 f"<= {TARGET_SINK_P99:.2f}): {verdict(point, lo, hi)}")
    return "\n".join(lines)


def paired_p99(base: list[Result], other: list[Result]) -> list[tuple[float, float]]:
    """(base, other) loop p99 of the rounds that ran back to back, where both have one, µs."""
    return [(y.loop_p99_us, x.loop_p99_us) for x, y in zip(other, base, strict=False)
            if x.loop_p99_us and y.loop_p99_us]


def loop_p99_ratio(base: list[Result], other: list[Result]) -> tuple[float, float, float]:
    """:func:`ratio_interval` of the loop p99 of two phases' rounds (NaN where no round has
    both)."""
    pairs = paired_p99(base, other)
    if not pairs:
        return math.nan, math.nan, math.nan
    return ratio_interval([p[0] for p in pairs], [p[1] for p in pairs])


def verdict(point: float, lo: float, hi: float, target: float = TARGET_SINK_P99) -> str:
    """``ok`` when the whole interval is within ``target``, ``MISSED`` when it is all beyond,
    otherwise undecided (more rounds narrow the interval). One round: the point alone."""
    if lo == hi:
        return "ok" if point <= target else "MISSED"
    if hi <= target:
        return "ok"
    if lo > target:
        return "MISSED"
    return "undecided: the interval spans the target; run more rounds"


# -- one run ----------------------------------------------------------------------------------

def round_spread(base: list[Result], other: list[Result], names: tuple[str, str] = ("off", "on")
                 ) -> str:
    """How the rounds agree: the loop p99 range of each phase over the rounds, and the ratio of
    each round's pair (round k of ``other`` over round k of ``base``, which ran back to back)."""
    b = [r.loop_p99_us for r in base if r.loop_p99_us]
    o = [r.loop_p99_us for r in other if r.loop_p99_us]
    pairs = [on / off for off, on in paired_p99(base, other)]
    if not b or not o or not pairs:
        return "per-round loop p99: not available"
    ok = sum(r <= TARGET_SINK_P99 for r in pairs)
    return (f"per-round loop p99: {min(b):.0f}-{max(b):.0f} µs {names[0]}, {min(o):.0f}-"
            f"{max(o):.0f} µs {names[1]}; paired ratios median {float(np.median(pairs)):.3f}, "
            f"range {min(pairs):.2f}-"
            f"{max(pairs):.2f}, {ok} of {len(pairs)} rounds within {TARGET_SINK_P99:.2f}")


def batch_period_s(rerun_yaml: str) -> float:
    """The view's batch period in the bench's rerun section (its default otherwise)."""
    import yaml

    from psn_daemon.config.rerun import RerunConfig

    sec = (yaml.safe_load(rerun_yaml.replace("{tmp}", "/tmp")) or {}).get("rerun") or {}
    return float(sec.get("batch_period_ms", RerunConfig.batch_period_ms)) * 1e-3


def round_order(phases: list[tuple[str, str]], k: int, *, hold: bool = False
                ) -> list[tuple[str, str]]:
    """The phases of round ``k`` (from 0) in rotating order (A B, B A, ...), so that a drift in
    the machine's load hits all alike; the first round, and every round while ``hold`` (the
    control still waits for a view phase's CPU share), in the given order."""
    if k == 0 or hold:
        return list(phases)
    return phases[k % len(phases):] + phases[:k % len(phases)]


def set_rt(pid: int, prio: int) -> None:
    """SCHED_FIFO at ``prio`` for ``pid`` (0: leave it alone); threads it starts inherit it."""
    if prio:
        os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(prio))


def catchup(client_rows: np.ndarray, t_stop_ns: int, t_cont_ns: int, rate_hz: int
            ) -> tuple[float, int, float]:
    """How fast the daemon drained its backlog after a stall: (estimates per second received
    from the end of the stall until it was caught up, estimates drained, seconds it took).

    Caught up = the first estimate after the stall whose lag (client receive time minus board
    time, less the median lag of the second before the stall) is under :data:`CAUGHT_LAG_MS`.
    The rate counts every estimate received meanwhile, the new ones included, so it is the
    drain rate itself (backlog / time + board rate)."""
    t_recv = client_rows[:, 1]
    t_board_ns = client_rows[:, 4] * 1000
    pre = (t_recv < t_stop_ns) & (t_recv >= t_stop_ns - 1_000_000_000)
    if not pre.any():
        return math.nan, 0, math.nan
    lag = t_recv - t_board_ns - int(np.median((t_recv - t_board_ns)[pre]))
    after = np.flatnonzero(t_recv >= t_cont_ns)
    ok = after[lag[after] < CAUGHT_LAG_MS * 1e6]
    if len(after) == 0 or len(ok) == 0:
        return math.nan, 0, math.nan
    n = int(ok[0] - after[0] + 1)
    dt = (t_recv[ok[0]] - t_cont_ns) * 1e-9
    return n / dt, n, dt


def run_once(label: str, sensors: int, rate_hz: int, duration_s: float, tmp: Path,
             extra_yaml: str = "", verbose: bool = False, rt: int = 0,
             base_config: Path | None = None, burn: tuple[float, float, str] | None = None,
             stall_s: float = 0.0) -> Result:
    """One phase: board, daemon, client and baseline reader; ``burn`` = (share of a CPU,
    period s, kind) adds the control's load process; ``stall_s`` stops the daemon (SIGSTOP)
    that long after the warm-up, with a board transmit buffer that holds the whole backlog,
    and measures its catch-up (:func:`catchup`)."""
    from psn_daemon.sim.board import SimBoard

    me = [sys.executable, str(Path(__file__).resolve())]
    out_c = tmp / f"{label}-client.npy"
    out_r = tmp / f"{label}-reader.npz"
    status = str(tmp / f"{label}-status.sock")
    procs: list[subprocess.Popen[str]] = []
    master = slave = -1
    board = None
    try:
        client = subprocess.Popen([*me, "--_role", "client", "--_out", str(out_c)],
                                  stdout=subprocess.PIPE, text=True)
        procs.append(client)
        set_rt(client.pid, rt)
        assert client.stdout is not None
        port = int(client.stdout.readline())
        cfg = write_config(tmp, sensors, rate_hz, port, extra_yaml, base_config)
        scen = write_scenario(tmp, cfg, duration_s + WARMUP_S + stall_s + 30.0, sensors, rate_hz,
                              tx_buffer_bytes=64 << 20 if stall_s else None)
        master, slave = pty.openpty()
        tty.setraw(slave)
        reader = subprocess.Popen([*me, "--_role", "reader", "--_path", os.ttyname(slave),
                                   "--_out", str(out_r)], stdout=subprocess.PIPE, text=True)
        procs.append(reader)
        set_rt(reader.pid, rt)
        assert reader.stdout is not None
        if reader.stdout.readline().strip() != "ready":
            raise RuntimeError("the baseline reader did not start")
        if burn is not None:
            burner = subprocess.Popen([*me, "--_role", "burner", "--_out",
                                       f"{burn[0]}:{burn[1]}:{burn[2]}"],
                                      stdout=subprocess.PIPE, text=True)
            procs.append(burner)
            assert burner.stdout is not None
            if burner.stdout.readline().strip() != "ready":
                raise RuntimeError("the control's load process did not start")
        board = SimBoard(scen, fast=False)
        tap = Tap(board, master)
        board.start()
        cmd = [sys.executable, "-m", "psn_daemon.cli.main", *(["-v"] if verbose else []), "run",
               "--config", str(cfg), "--port", board.port, "--status-socket", status,
               "--status-line", "off"]
        daemon = subprocess.Popen(cmd, cwd=tmp, stdout=subprocess.DEVNULL,
                                  stderr=None if verbose else subprocess.DEVNULL, text=True)
        procs.insert(0, daemon)
        set_rt(daemon.pid, rt)
        t_wait = time.monotonic() + 60.0
        while board.firmware.counters.samples_sent == 0:
            if daemon.poll() is not None or time.monotonic() > t_wait:
                raise RuntimeError(f"daemon did not start streaming (exit {daemon.poll()}); "
                                   f"rerun with -v: {' '.join(cmd)}")
            time.sleep(0.05)
        time.sleep(WARMUP_S)
        t_stop = t_cont = 0
        if stall_s:
            t_stop = time.monotonic_ns()
            daemon.send_signal(signal.SIGSTOP)
            time.sleep(stall_s)
            t_cont = time.monotonic_ns()
            daemon.send_signal(signal.SIGCONT)
        t0, cpu0, hc0 = time.monotonic_ns(), proc_cpu_s(daemon.pid), children_cpu_s(daemon.pid)
        time.sleep(duration_s)
        t1, cpu1, hc1 = time.monotonic_ns(), proc_cpu_s(daemon.pid), children_cpu_s(daemon.pid)
        st = query_status(status)
        time.sleep(TAIL_S)
        board_stats = board.stats()
    finally:
        for p in procs:  # daemon first, so that the client sees its last estimates
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
        if board is not None:
            board.stop()
        for fd in (master, slave):
            if fd >= 0:
                os.close(fd)
    res = analyse(label, sensors, rate_hz, tap, out_c, out_r, t0, t1, cpu1 - cpu0, st,
                  board_stats)
    if stall_s:
        hz, n, dt = catchup(np.load(out_c), t_stop, t_cont, rate_hz)
        res = dataclasses.replace(res, catchup_hz=hz, catchup_n=n, catchup_s=dt, stall_s=stall_s)
    return dataclasses.replace(res, helpers_cpu=(hc1 - hc0) / ((t1 - t0) * 1e-9))


def analyse(label: str, sensors: int, rate_hz: int, tap: Tap, out_c: Path, out_r: Path,
            t0: int, t1: int, cpu_s: float, st: dict[str, Any] | None,
            board_stats: dict[str, Any]) -> Result:
    written_d = samples_times(tap.daemon_writes)
    written_b = samples_times(tap.baseline_writes)
    z = np.load(out_r)
    pos = np.concatenate([[0], np.cumsum(z["lens"])])
    raw = z["data"].tobytes()
    read_chunks = [(int(t), raw[pos[i]:pos[i + 1]]) for i, t in enumerate(z["times"])]
    read_b = samples_times(read_chunks)
    cl = np.load(out_c)
    recv = {int(s): (int(tr), int(th), int(ts)) for s, tr, th, ts in cl[:, :4]}
    window = sorted(s for s, t in written_d.items() if t0 <= t <= t1)
    got = [s for s in window if s in recv]
    lat = np.array([recv[s][0] - written_d[s] for s in got]) * 1e-3
    rd = np.array([recv[s][1] - written_d[s] for s in got]) * 1e-3
    proc = np.array([recv[s][2] - recv[s][1] for s in got]) * 1e-3
    inproc = np.array([recv[s][0] - recv[s][1] for s in got]) * 1e-3
    base = np.array([read_b[s] - written_b[s] for s in window if s in read_b and s in written_b]
                    ) * 1e-3
    loop = (st or {}).get("loop_us") or {}

    def q(a: np.ndarray, p: float) -> float:
        return float(np.percentile(a, p)) if len(a) else float("nan")

    return Result(label=label, sensors=sensors, rate_hz=rate_hz, window_s=(t1 - t0) * 1e-9,
                  written=len(window), received=len(got), dropped=len(window) - len(got),
                  board_dropped_tx=int(board_stats.get("board_dropped_tx", 0)),
                  lat_med_us=q(lat, 50), lat_p99_us=q(lat, 99),
                  base_med_us=q(base, 50), base_p99_us=q(base, 99),
                  added_med_us=q(lat, 50) - q(base, 50), read_med_us=q(rd, 50),
                  proc_med_us=q(proc, 50), inproc_med_us=q(inproc, 50),
                  inproc_p99_us=q(inproc, 99), cpu=cpu_s / ((t1 - t0) * 1e-9),
                  loop_p50_us=loop.get("p50"), loop_p99_us=loop.get("p99"))


def run_catchup(a: argparse.Namespace, modes: list[tuple[int, int]]) -> int:
    """``--catchup S``: the drain rate after a stall of the daemon, per mode, over the rounds."""
    ok = True
    with tempfile.TemporaryDirectory(prefix="psn-bench-") as td, \
            progress(len(modes) * a.rounds, desc="bench_e2e catch-up", unit="run") as bar:
        for m, r in modes:
            rs = []
            for _ in range(a.rounds):
                bar.set_postfix_str(f"{m}x{r}Hz")
                res = run_once(f"{m}x{r}Hz+catchup", m, r, a.duration, Path(td), "", a.verbose,
                               a.rt, a.config.resolve() if a.config else None, None,
                               stall_s=a.catchup)
                bar.update(1)
                rs.append(res)
                bar.write("\n".join(res.lines()))
            ratios = sorted(x.catchup_hz / r for x in rs)
            med = float(np.median(ratios))
            ok = ok and med >= TARGET_CATCHUP
            bar.write(f"catch-up {m}x{r}Hz after {a.catchup:g} s stalls: median {med:.2f}x the "
                  f"board's rate over {len(rs)} rounds (min {ratios[0]:.2f}, max "
                  f"{ratios[-1]:.2f}; target >= {TARGET_CATCHUP:g}x: "
                  f"{'ok' if med >= TARGET_CATCHUP else 'MISSED'})")
    load = os.getloadavg()
    print(f"host: {os.cpu_count()} CPUs, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    return 0 if ok else 1


# -- main -------------------------------------------------------------------------------------

def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="measurement window, s")
    ap.add_argument("--big", action="store_true", help="500 Hz with 64 sensors instead")
    ap.add_argument("--all", action="store_true", help="both: 1 kHz/4 sensors and 500 Hz/64")
    ap.add_argument("--rate", type=int, default=None, help="override the sample rate, Hz")
    ap.add_argument("--sensors", type=int, default=None, help="override the sensor count")
    ap.add_argument("--rerun", action="store_true",
                    help="add a run with the rerun view on (the daemon's child process "
                         "subscribing on Zenoh, recording an .rrd), and compare")
    ap.add_argument("--rerun-yaml", default="rerun:\n  rrd: {tmp}/bench.rrd\n",
                    help="config section that turns the view on ({tmp}: the work dir)")
    ap.add_argument("--rounds", type=int, default=1,
                    help="repeat the phases this often in rotating order and compare medians, "
                         "with a 90 %% bootstrap interval (the loop's p99 comes from the status "
                         "socket's last 4096 frames, so use --duration 4 with --rounds)")
    ap.add_argument("--control", nargs="?", const="python", choices=("python", "memory"),
                    default=None,
                    help="with --rerun: add the control phase (the view off, a process burning "
                         "the CPU share the view used): in pure Python (default) "
                         "or in a memory-bound numpy loop; see the module docstring")
    ap.add_argument("--record", action="store_true",
                    help="add a run with the MCAP recorder on, and compare")
    ap.add_argument("--rt", type=int, default=0, metavar="PRIO",
                    help="run the board, daemon, client and baseline reader SCHED_FIFO at PRIO "
                         "(needs root or CAP_SYS_NICE): shields the measurement from other load "
                         "on the host, equally for the daemon and the baseline")
    ap.add_argument("--config", type=Path, default=None,
                    help="the 4-sensor config to run (default config/psn4.yaml; without "
                         "board: and stream: sections, which the bench adds)")
    ap.add_argument("--json", type=Path, default=None,
                    help="also write the results here: each phase's medians and every round")
    ap.add_argument("--pool", type=Path, nargs="+", default=None, metavar="JSON",
                    help="run nothing: pool the rounds of other --json results of the same "
                         "code (--rerun) and print each run's loop p99 ratio and the pooled one "
                         "(see pooled_interval)")
    ap.add_argument("--markdown", type=Path, nargs="?", const=BENCHMARKS_PAGE, default=None,
                    metavar="PATH", help="also write the table into this page's bench_e2e "
                    "section (default docs/benchmarks.md)")
    ap.add_argument("--catchup", type=float, default=None, metavar="S",
                    help="run nothing else: stop the daemon (SIGSTOP) for S seconds after the "
                         "warm-up, the board buffering everything, and measure how fast it "
                         f"drains the backlog against the board's rate (target >= "
                         f"{TARGET_CATCHUP:g}x); with --rounds, the median over the rounds")
    ap.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    ap.add_argument("-v", "--verbose", action="store_true", help="show the daemon's log")
    ap.add_argument("--_role", help=argparse.SUPPRESS)
    ap.add_argument("--_out", help=argparse.SUPPRESS)
    ap.add_argument("--_path", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a._role == "client":
        _role_client(a._out)
        return 0
    if a._role == "reader":
        _role_reader(a._path, a._out)
        return 0
    if a._role == "burner":
        share, period, kind = a._out.split(":")
        _role_burner(float(share), float(period), kind)
        return 0
    if a.pool:
        try:
            report = pool_files(a.pool)
        except ValueError as exc:
            ap.error(str(exc))
        print(report)
        return 0 if report.rsplit(": ", 1)[1] == "ok" else 1
    if a.control and not a.rerun:
        ap.error("--control compares with the view phase: add --rerun")
    set_quiet(a.quiet or a.verbose)   # with -v the daemon's log lines would tear the bar
    logging.basicConfig(level=logging.INFO if a.verbose else logging.WARNING)
    set_rt(0, a.rt)  # this process: the simulated board's thread inherits it
    modes = [(4, 1000), (64, 500)] if a.all else [(64, 500)] if a.big else [(4, 1000)]
    if a.rate or a.sensors:
        modes = [(a.sensors or m, a.rate or r) for m, r in modes[:1]]
    if a.catchup is not None:
        return run_catchup(a, modes)
    results: list[Result] = []
    all_rounds: list[Result] = []         # every round of every phase, for --json
    sinks_ok = True
    notes: list[str] = []                 # the comparisons, for --markdown
    n_phases = 1 + a.rerun + a.record + bool(a.control)
    with tempfile.TemporaryDirectory(prefix="psn-bench-") as td, \
            progress(len(modes) * n_phases * a.rounds, desc="bench_e2e", unit="run") as bar:

        def say(line: str) -> None:
            bar.write(line)
            notes.append(line.strip())
        tmp = Path(td)
        for m, r in modes:
            # Phases of one mode run back to back, each with a fresh board and daemon, so that
            # a sink's cost is the difference between two runs under the same conditions.
            phases = [(f"{m}x{r}Hz", "")]
            view = f"{m}x{r}Hz+view"
            if a.rerun:
                phases.append((view, a.rerun_yaml.format(tmp=tmp)))
            if a.record:
                phases.append((f"{m}x{r}Hz+record",
                               f"record:\n  enabled: true\n  path: {tmp}/{m}x{r}-{{index}}.mcap\n"))
            control = f"{m}x{r}Hz+control"
            if a.control:
                phases.insert(2, (control, ""))
            runs: dict[str, list[Result]] = {label: [] for label, _ in phases}
            for k in range(a.rounds):
                # Rotating order (A B, B A, ...): a drift in the machine's load hits all alike.
                # The control runs after a view phase in the first round, and burns the median
                # of the view's CPU shares measured so far.
                order = round_order(phases, k, hold=bool(a.control) and not runs[view])
                for label, extra in order:
                    burn = None
                    if label == control:
                        share = float(np.median([x.helpers_cpu for x in runs[view]]))
                        burn = (share, batch_period_s(a.rerun_yaml), a.control)
                    bar.set_postfix_str(label)
                    res = run_once(label, m, r, a.duration, tmp, extra, a.verbose, a.rt,
                                   a.config.resolve() if a.config else None, burn)
                    bar.update(1)     # between two runs: nothing here touches a measurement
                    if burn is not None:
                        res = dataclasses.replace(res, control_cpu=burn[0])
                    runs[label].append(res)
                    if a.rounds > 1:
                        res = dataclasses.replace(res, label=f"{label} round {k + 1}/{a.rounds}")
                    bar.write("\n".join(res.lines()))
            mode_results = [median_result(rs) for rs in runs.values()]
            base = mode_results[0]
            if a.rounds > 1:
                bar.write(f"\nmedians over {a.rounds} rounds of {a.duration:g} s:")
            for other in mode_results[1:]:
                ratio, lo, hi = loop_p99_ratio(runs[base.label], runs[other.label])
                said = verdict(ratio, lo, hi)
                if other.label == control:
                    say(f"control: a process that only burns {100 * other.control_cpu:.1f} % of "
                        f"a CPU ({a.control}; the view process's share) with the view off:")
                else:
                    sinks_ok = sinks_ok and said == "ok"
                interval = f", {100 * INTERVAL:.0f} % interval {lo:.3f}-{hi:.3f}" if lo < hi else ""
                say(f"{other.label} vs {base.label}: daemon loop p99 {other.loop_p99_us:.1f} vs "
                    f"{base.loop_p99_us:.1f} µs (ratio {ratio:.3f}{interval}; target <= "
                    f"{TARGET_SINK_P99:.2f}: {said}), "
                    f"p50 {other.loop_p50_us:.1f} vs {base.loop_p50_us:.1f} µs; "
                    f"e2e median {other.lat_med_us:.1f} vs {base.lat_med_us:.1f} µs, p99 "
                    f"{other.lat_p99_us:.1f} vs {base.lat_p99_us:.1f} µs; CPU "
                    f"{100 * other.cpu:.1f} vs {100 * base.cpu:.1f} %")
                if a.rounds > 1:
                    names = ("off", "control" if other.label == control else "on")
                    say("   " + round_spread(runs[base.label], runs[other.label], names))
            if a.control:
                rr_ = next(x for x in mode_results if x.label == view)
                cc = next(x for x in mode_results if x.label == control)
                ratio, lo, hi = loop_p99_ratio(runs[control], runs[rr_.label])
                interval = f" ({100 * INTERVAL:.0f} % interval {lo:.3f}-{hi:.3f})" if lo < hi else ""
                say(f"view vs control: loop p99 ratio {ratio:.3f}{interval}, p50 "
                    f"ratio {(rr_.loop_p50_us or math.nan) / (cc.loop_p50_us or math.nan):.3f} "
                    "(what the view adds beyond its CPU share)")
                if a.rounds > 1:
                    say("   " + round_spread(runs[control], runs[rr_.label], ("control", "view")))
            results += mode_results
            all_rounds += [x for rs in runs.values() for x in rs]
        load = os.getloadavg()
        say(f"scheduling: {'SCHED_FIFO ' + str(a.rt) if a.rt else 'normal (SCHED_OTHER)'}; "
            f"host: {os.cpu_count()} CPUs, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} "
            "(other work on the host inflates every latency here, baseline included)")
    if a.json is not None:
        a.json.write_text(json.dumps({"medians": [r.__dict__ for r in results],
                                      "rounds": [r.__dict__ for r in all_rounds]}, indent=2))
    ok = all(r.dropped == 0 and r.added_med_us <= TARGET_ADDED_US and r.cpu <= TARGET_CPU
             for r in results if r.sensors == 4 and "+" not in r.label)
    if a.markdown is not None:
        print(f"wrote {write_markdown(a.markdown, results, notes, a.rounds, a.duration)}")
    return 0 if ok and sinks_ok else 1


def write_markdown(path: Path, results: list[Result], notes: list[str], rounds: int,
                   duration_s: float) -> Path:
    """The bench_e2e section of the benchmarks page: one row per phase, then the comparisons."""
    from psn_daemon.report_markdown import table, write_benchmark

    def us(v: float | None) -> str:
        return "-" if v is None or math.isnan(v) else f"{v:.1f}"

    rows = [(r.label, f"{r.written}", f"{r.dropped}", us(r.lat_med_us), us(r.lat_p99_us),
             us(r.base_med_us), us(r.base_p99_us), us(r.added_med_us), f"{100 * r.cpu:.1f}",
             us(r.loop_p50_us), us(r.loop_p99_us)) for r in results]
    per = f"medians over {rounds} rounds of {duration_s:g} s" if rounds > 1 else \
        f"one window of {duration_s:g} s"
    body = "\n".join([
        f"Simulated board → pty → `psn-daemon run` → UDP → client, {per}. Latencies in µs from "
        "the board's pty write; the baseline is a bare pty read of the same frames; *added* is "
        "the difference of the medians. Targets at 1 kHz with 4 sensors: no drops, added "
        f"median ≤ {TARGET_ADDED_US:g} µs, daemon CPU ≤ {100 * TARGET_CPU:g} % of a core.", "",
        table(("phase", "frames", "dropped", "e2e median", "e2e p99", "baseline median",
               "baseline p99", "added", "CPU %", "loop p50", "loop p99"), rows, "lrrrrrrrrrr"),
        "", *(f"- {n}" for n in notes)])
    return write_benchmark("bench_e2e", "End to end: board to controller", body, path)


if __name__ == "__main__":
    sys.exit(main())
