#!/usr/bin/env python3
"""What publishing on Zenoh costs the 1 kHz loop, and whether a subscriber gets every estimate.

**Loop cost** (in one process, paired). The daemon's own
:class:`~psn_daemon.daemon.pipeline.Pipeline` is built once per variant from the same config, and
every millisecond (paced by the wall clock, as the board would) the same SAMPLES frame is fed
to each, in rotating order, each ``feed`` timed (decode, EKF, sink hooks):

- ``off``: no sink;
- ``zenoh``: the Zenoh sink, with one subscriber attached over loopback TCP (a child process);
  it asks for the per-sensor detail, so the loop builds a StepDetail at 200 Hz and on notable
  steps and the sink packs and puts it;
- ``udp``: the controller stream's sink, to a UDP port the child process drains;
- ``udp+zenoh``: both, as the daemon runs by default (the Zenoh sink forwards the stream
  sink's datagram instead of packing its own);
- ``zenoh unbatched``: the Zenoh sink on a session with Zenoh's batching off (an option tried
  against the daemon's session config).

Reported per variant: the median (over rounds) of the per-frame median, mean and p99, and the
paired per-frame differences: ``zenoh - off`` (what publishing adds, the target: at most 20 µs
median), ``udp - off``, ``udp+zenoh - udp`` and ``zenoh unbatched - zenoh``.

**The sends alone**, on a buffer of the controller datagram's size: ``sendto`` on an unconnected
socket, ``send`` on a connected one (what the stream sink does), the Zenoh estimate publisher's ``put`` on the
daemon's session config, and the options tried against it, each on a session of its own: an
express publisher (its messages not batched), Zenoh's batching off, the low-latency transport
(``put, lowlatency``: no TX thread, the caller writes to the link), and the daemon's put right
after a connected send, as the loop issues it behind the stream sink (only the put timed).
Every other millisecond all of them run in rotating order; in the milliseconds between, one
of them runs alone, after a millisecond without it, as the loop's send and put do.

**Completeness.** ``psn-daemon run --sim`` (the stationary scenario of paper 4.1, paced in real
time, for ``--run-s`` seconds at 1 kHz) publishes on Zenoh to a subscriber in this process over
loopback TCP; every estimate received is counted by its ``index`` against the number the
daemon says it published, and its latency taken from ``t_host_ns`` (the frame's host receive
time) to the subscriber's callback. Targets: 100 % received, latency p50 at most 300 µs.

Usage::

    tools/bench_zenoh.py                      # 5 rounds x 4 s of loop cost, a 60 s run
    tools/bench_zenoh.py --rounds 3 --seconds 3 --run-s 10
    tools/bench_zenoh.py --markdown           # also write the tables into docs/benchmarks.md
    tools/bench_zenoh.py --quiet              # no progress bar on a terminal
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from psn_daemon.client import DATAGRAM  # noqa: E402
from psn_daemon.progress import progress, set_quiet  # noqa: E402
from psn_daemon.report_markdown import BENCHMARKS_PAGE  # noqa: E402

log = logging.getLogger("bench_zenoh")
VARIANTS = ("off", "zenoh", "udp", "udp+zenoh", "zenoh unbatched")
SENDS = ("sendto", "connected send", "zenoh put", "put, express", "put, batching off",
         "put, lowlatency", "put after a send")
ALONE = "alone: "
#: the Zenoh options tried against the daemon's session config (``zenoh put``), each on a
#: session of its own: Zenoh's batching off, and its low-latency transport (which writes to the
#: link from the caller's thread, no TX queue; both ends must have it, and it excludes QoS)
NO_BATCHING = {"transport/link/tx/queue/batching/enabled": False}
LOWLATENCY = {"transport/unicast/lowlatency": True, "transport/unicast/qos/enabled": False}
COST_TARGET_US = 20.0
LATENCY_TARGET_US = 300.0
WARMUP = 500          # frames left out of each round: caches, the filter's convergence

#: the observer: a Zenoh subscriber counting estimates (of every device) and a UDP port it
#: drains, until stdin closes; prints "ready <udp port>" once subscribed, then the count. Its
#: first argument: further Zenoh config keys (JSON), the rest the endpoints to connect
_CHILD = r"""
import json, os, socket, sys, threading, zenoh
zenoh.init_log_from_env_or("error")
c = zenoh.Config()
c.insert_json5("mode", '"peer"')
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("listen/endpoints", "[]")
c.insert_json5("connect/endpoints", json.dumps(sys.argv[2:]))
for k, v in json.loads(sys.argv[1]).items():
    c.insert_json5(k, json.dumps(v))
s = zenoh.open(c)
n = [0]
sub = s.declare_subscriber("psn/*/estimate", lambda smp: n.__setitem__(0, n[0] + 1))
u = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
u.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
u.bind(("127.0.0.1", 0))
def drain():
    while True:
        u.recv(2048)
threading.Thread(target=drain, daemon=True).start()
print("ready", u.getsockname()[1], flush=True)
sys.stdin.read()
print(n[0], flush=True)
os._exit(0)
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Observer:
    """The child process: a Zenoh subscriber over TCP and a drained UDP port."""

    def __init__(self, *endpoints: str, extra: dict[str, Any] | None = None) -> None:
        self.proc = subprocess.Popen([sys.executable, "-c", _CHILD, json.dumps(extra or {}),
                                      *endpoints],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline().split()
        if not line or line[0] != "ready":
            raise RuntimeError("the observer process did not start")
        self.udp_port = int(line[1])

    def close(self) -> int:
        out, _ = self.proc.communicate("", timeout=30)
        return int(out.strip() or -1)


def _wait(pred: Any, timeout_s: float = 10.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.01)
    return bool(pred())


def _paced(k: int, t0: float, period_s: float = 1e-3) -> None:
    target = t0 + k * period_s
    while True:
        now = time.perf_counter()
        if now >= target:
            return
        time.sleep(min(2e-4, target - now))


def cost_round(seconds: float, r: int) -> dict[str, Any]:
    """One round of the paired loop-cost measurement; per-frame times in µs per variant."""
    from test_daemon_fakes import FakeBoard, psn4

    from psn_daemon.config.stream import Destination
    from psn_daemon.config.zenoh import ZenohConfig
    from psn_daemon.daemon.pipeline import Pipeline
    from psn_daemon.publish.session import open_session
    from psn_daemon.sinks.udp_stream import UdpStreamSink
    from psn_daemon.sinks.zenoh_sink import ZenohSink

    cfg = psn4()
    # the udp+zenoh variant has a session of its own, as a second daemon would
    zc = ZenohConfig(device="bench", listen=(f"tcp/127.0.0.1:{free_port()}",))
    zc2 = ZenohConfig(device="bench2", listen=(f"tcp/127.0.0.1:{free_port()}",))
    zs, zs2 = ZenohSink(open_session(zc), zc, cfg), ZenohSink(open_session(zc2), zc2, cfg)
    # the option tried in the loop: the same sink on a session with Zenoh's batching off
    port3 = free_port()
    zc3 = ZenohConfig(device="bench3", listen=(f"tcp/127.0.0.1:{port3}",))
    zs3 = ZenohSink(_session(port3, NO_BATCHING), zc3, cfg)
    obs = Observer(zc.listen[0], zc2.listen[0], zc3.listen[0])
    dest = (Destination("127.0.0.1", obs.udp_port),)
    udp, udp2 = UdpStreamSink(dest), UdpStreamSink(dest)
    zs2.wire_source = udp2
    sinks: dict[str, tuple[Any, ...]] = {"off": (), "zenoh": (zs,), "udp": (udp,),
                                         "udp+zenoh": (udp2, zs2), "zenoh unbatched": (zs3,)}
    try:
        if not _wait(lambda: zs.matched() and zs2.matched() and zs3.matched()):
            raise RuntimeError("the observer did not subscribe within 10 s")
        pipes = {v: Pipeline(cfg, sinks=s) for v, s in sinks.items()}
        board = FakeBoard(cfg)
        info = board.info_frame()
        for p in pipes.values():
            p.feed(info, 0)
        n = int(seconds * 1000) + WARMUP
        frames = [f + b"\x00" for f in board.samples(n).split(b"\x00") if f]
        ts = {v: np.empty(len(frames)) for v in VARIANTS}
        with_detail = np.zeros(len(frames), dtype=bool)   # the zenoh sink put a detail
        j = r % len(VARIANTS)
        order = VARIANTS[j:] + VARIANTS[:j]
        t0 = time.perf_counter()
        for k, f in enumerate(frames):
            _paced(k, t0)
            n_detail = zs.sent["detail"]
            for v in order:
                a = time.perf_counter_ns()
                pipes[v].feed(f, a)
                ts[v][k] = time.perf_counter_ns() - a
            with_detail[k] = zs.sent["detail"] != n_detail
            order = order[1:] + order[:1]
        sent = zs.sent["estimate"] + zs2.sent["estimate"] + zs3.sent["estimate"]
    finally:
        for s in (zs, zs2, zs3, udp, udp2):
            s.close()
        received = obs.close()
    out: dict[str, Any] = {v: t[WARMUP:] / 1e3 for v, t in ts.items()}
    out["_detail"] = with_detail[WARMUP:]
    out["_sent"], out["_received"] = sent, received
    return out


def _session(port: int, extra: dict[str, Any] | None = None) -> Any:
    """The daemon's session config listening on ``port``, with ``extra`` Zenoh keys."""
    import zenoh

    from psn_daemon.config.zenoh import ZenohConfig
    from psn_daemon.publish.session import init_logging, zenoh_config

    cfg = zenoh_config(ZenohConfig(listen=(f"tcp/127.0.0.1:{port}",)))
    for k, v in (extra or {}).items():
        cfg.insert_json5(k, json.dumps(v))
    init_logging()
    return zenoh.open(cfg)


def sends_round(seconds: float) -> dict[str, np.ndarray]:
    """The sends alone, alternating every millisecond on one buffer of the controller datagram's
    size (µs)."""
    import zenoh

    # Each put has a session of its own, so each pays its own TX thread's wake-up after a
    # millisecond without a put, as the daemon's does.
    extra = {"zenoh put": {}, "put, express": {}, "put, batching off": NO_BATCHING,
             "put, lowlatency": LOWLATENCY, "put after a send": {}}
    ports = {k: free_port() for k in extra}
    sessions = {k: _session(ports[k], x) for k, x in extra.items()}
    obs = Observer(*(f"tcp/127.0.0.1:{ports[k]}" for k in extra if k != "put, lowlatency"))
    obs_ll = Observer(f"tcp/127.0.0.1:{ports['put, lowlatency']}", extra=LOWLATENCY)
    pubs = {k: z.declare_publisher(f"psn/b{i}/estimate", express=k == "put, express",
                                   congestion_control=zenoh.CongestionControl.DROP)
            for i, (k, z) in enumerate(sessions.items())}
    addr = ("127.0.0.1", obs.udp_port)
    plain = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    plain.bind(("0.0.0.0", 0))
    plain.setblocking(False)
    conn = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    conn.connect(addr)
    conn.setblocking(False)
    buf = bytearray(DATAGRAM.size)
    put = pubs.pop("put after a send").put

    def timed(call: Any) -> Any:
        def run() -> int:
            a = time.perf_counter_ns()
            call(buf)
            return time.perf_counter_ns() - a
        return run

    def after_send() -> int:
        conn.send(buf)
        a = time.perf_counter_ns()
        put(buf)
        return time.perf_counter_ns() - a

    calls = {"sendto": timed(lambda b: plain.sendto(b, addr)), "connected send": timed(conn.send),
             **{k: timed(p.put) for k, p in pubs.items()}, "put after a send": after_send}
    n = int(seconds * 1000)
    ts = {s: np.empty(n // 2) for s in SENDS}
    alone: dict[str, list[float]] = {s: [] for s in SENDS}
    try:
        for p in (*pubs.values(), put.__self__):
            if not _wait(lambda p=p: p.matching_status.matching):
                raise RuntimeError("an observer did not subscribe within 10 s")
        t0 = time.perf_counter()
        for k in range(n // 2 * 2):
            _paced(k, t0)
            if k % 2:        # one call alone, after a millisecond without it, as in the loop
                s = SENDS[k // 2 % len(SENDS)]
                alone[s].append(calls[s]())
                continue
            j = k // 2 % len(SENDS)
            for s in SENDS[j:] + SENDS[:j]:
                ts[s][k // 2] = calls[s]()
    finally:
        plain.close()
        conn.close()
        for p in (*pubs.values(), put.__self__):
            p.undeclare()
        for z in sessions.values():
            z.close()
        obs.close()
        obs_ll.close()
    out = {s: t / 1e3 for s, t in ts.items()}
    out.update({ALONE + s: np.array(t) / 1e3 for s, t in alone.items()})
    return out


class Collector:
    """Estimates received by this process's subscriber: (payload, receive time)."""

    def __init__(self, port: int) -> None:
        from psn_daemon.config.zenoh import ZenohConfig
        from psn_daemon.publish import encoding as enc
        from psn_daemon.publish.session import open_session

        self.session = open_session(ZenohConfig(listen=(f"tcp/127.0.0.1:{port}",)))
        self.got: list[tuple[bytes, int]] = []
        self._lock = threading.Lock()
        self.sub = self.session.declare_subscriber(enc.selector("estimate"), self._on)

    def _on(self, sample: Any) -> None:
        t = time.monotonic_ns()
        b = sample.payload.to_bytes()
        with self._lock:
            self.got.append((b, t))

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def completeness(run_s: float, tmp: Path) -> dict[str, Any]:
    """A ``psn-daemon run --sim`` of ``run_s`` s at 1 kHz publishing to this process."""
    from psn_daemon.publish import encoding as enc

    text = (ROOT / "config" / "scenarios" / "paper_4_1_stationary.yaml").read_text()
    text = re.sub(r"duration_s: [0-9.]+", f"duration_s: {run_s:g}", text, count=1)
    text = text.replace("config: ../psn4.yaml", f"config: {ROOT / 'config' / 'psn4.yaml'}")
    scen = tmp / "run.yaml"
    scen.write_text(text + "\nboard:\n  at_end: stop\n")
    sub_port, pub_port = free_port(), free_port()
    col = Collector(sub_port)
    cmd = [sys.executable, "-m", "psn_daemon.cli.main", "-v", "run", "--config",
           str(ROOT / "config" / "psn4.yaml"), "--sim", str(scen), "--status-line", "off",
           "--status-socket", "none", "--sinks", "zenoh", "--zenoh-device", "bench",
           "--zenoh-listen", f"tcp/127.0.0.1:{pub_port}",
           "--zenoh-connect", f"tcp/127.0.0.1:{sub_port}"]
    t_start = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            cwd=ROOT)
    with progress(total=round(run_s), desc="bench_zenoh run", unit="s") as bar:
        done = 0
        while proc.poll() is None:
            time.sleep(0.5)
            el = min(round(run_s), int(time.monotonic() - t_start))
            if el > done:
                bar.update(el - done)
                done = el
    stderr = proc.stderr.read() if proc.stderr else ""
    time.sleep(0.5)
    col.close()
    m = re.search(r"zenoh closed: (\d+) estimate", stderr)
    if proc.returncode != 0 or m is None:
        raise RuntimeError(f"the daemon failed (exit {proc.returncode}):\n{stderr[-3000:]}")
    published = int(m.group(1))
    idx = np.empty(len(col.got), dtype=np.int64)
    lat = np.empty(len(col.got))
    inside = np.empty(len(col.got))     # t_host_ns to the sink's packing (t_send_ns)
    for i, (b, t) in enumerate(col.got):
        e = enc.decode_estimate(b)
        idx[i] = e.index
        lat[i] = (t - e.t_host_ns) / 1e3
        inside[i] = (e.t_send_ns - e.t_host_ns) / 1e3
    unique = np.unique(idx)
    return {"published": published, "received": len(idx), "unique": len(unique),
            "lost": published - len(unique), "in_order": bool(np.all(np.diff(idx) > 0)),
            "p50": float(np.median(lat)) if len(lat) else float("nan"),
            "p99": float(np.percentile(lat, 99)) if len(lat) else float("nan"),
            "max": float(lat.max()) if len(lat) else float("nan"),
            "inside_p50": float(np.median(inside)) if len(lat) else float("nan"),
            "transit_p50": float(np.median(lat - inside)) if len(lat) else float("nan")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5, help="loop-cost rounds")
    ap.add_argument("--seconds", type=float, default=4.0, help="per loop-cost round, s")
    ap.add_argument("--run-s", type=float, default=60.0, help="completeness run, s")
    ap.add_argument("--markdown", type=Path, nargs="?", const=BENCHMARKS_PAGE, default=None,
                    metavar="PATH", help="also write the tables into this page's bench_zenoh "
                    "section (default docs/benchmarks.md)")
    ap.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    a = ap.parse_args(argv)
    set_quiet(a.quiet)
    logging.basicConfig(level=logging.WARNING)

    rounds: list[dict[str, Any]] = []
    sends: list[dict[str, np.ndarray]] = []
    with progress(a.rounds, desc="bench_zenoh loop cost", unit="round") as bar:
        for r in range(a.rounds):
            rounds.append(cost_round(a.seconds, r))
            sends.append(sends_round(min(a.seconds, 3.0)))
            d = rounds[-1]["zenoh"] - rounds[-1]["off"]
            bar.write(f"round {r + 1}/{a.rounds}: zenoh - off median {np.median(d):.1f} µs, "
                      f"received {rounds[-1]['_received']} of {rounds[-1]['_sent']}")
            bar.update(1)

    def over_rounds(f: Any) -> float:
        return float(np.median([f(x) for x in rounds]))

    stats = {v: (over_rounds(lambda x, v=v: np.median(x[v])),
                 over_rounds(lambda x, v=v: np.mean(x[v])),
                 over_rounds(lambda x, v=v: np.percentile(x[v], 99))) for v in VARIANTS}
    pairs = (("zenoh", "off"), ("udp", "off"), ("udp+zenoh", "udp"), ("zenoh unbatched", "zenoh"))
    diffs = {p: (over_rounds(lambda x, p=p: np.median(x[p[0]] - x[p[1]])),
                 over_rounds(lambda x, p=p: np.mean(x[p[0]] - x[p[1]])),
                 over_rounds(lambda x, p=p: np.percentile(x[p[0]] - x[p[1]], 25)),
                 over_rounds(lambda x, p=p: np.percentile(x[p[0]] - x[p[1]], 75))) for p in pairs}
    # the frames with a detail (200 Hz and notable steps) against those without
    det = {w: over_rounds(lambda x, w=w: np.median((x["zenoh"] - x["off"])[x["_detail"] == w]))
           for w in (True, False)}
    det_share = over_rounds(lambda x: np.mean(x["_detail"]))
    send_med = {s: float(np.median([np.median(x[s]) for x in sends])) for s in SENDS}
    send_p99 = {s: float(np.median([np.percentile(x[s], 99) for x in sends])) for s in SENDS}
    send_iqr = {s: tuple(float(np.median([np.percentile(x[s], q) for x in sends]))
                         for q in (25, 75)) for s in SENDS}
    # each option against the daemon's put of the same millisecond: median and IQR over the
    # milliseconds, medians over the rounds
    alone = {s: tuple(float(np.median([np.percentile(x[ALONE + s], q) for x in sends]))
                      for q in (50, 25, 75)) for s in SENDS}
    opt_diff = {s: tuple(float(np.median([np.percentile(x[s] - x["zenoh put"], q)
                                          for x in sends])) for q in (50, 25, 75))
                for s in SENDS[3:]}
    n_sent = sum(x["_sent"] for x in rounds)
    n_recv = sum(x["_received"] for x in rounds)

    load = os.getloadavg()[0]
    print(f"\nper-frame loop time (Pipeline.feed), µs: median over {a.rounds} rounds of "
          f"{a.seconds:g} s at 1 kHz; load average {load:.2f}")
    for v in VARIANTS:
        print(f"  {v:<10} median {stats[v][0]:6.1f}  mean {stats[v][1]:6.1f}  p99 "
              f"{stats[v][2]:6.1f}")
    for p in pairs:
        print(f"  {p[0]} - {p[1]}: median {diffs[p][0]:.1f} µs (IQR {diffs[p][2]:.1f} to "
              f"{diffs[p][3]:.1f}), mean {diffs[p][1]:.1f}")
    print(f"  zenoh - off on the {100 * det_share:.0f} % of frames with a detail: median "
          f"{det[True]:.1f} µs; without: {det[False]:.1f} µs")
    print(f"  the observer received {n_recv} of {n_sent} estimates published in these rounds")
    print("sends alone, µs: " + ", ".join(
        f"{s} median {send_med[s]:.1f} (IQR {send_iqr[s][0]:.1f} to {send_iqr[s][1]:.1f}, p99 "
        f"{send_p99[s]:.1f})" for s in SENDS))
    print("options - zenoh put of the same ms, µs: " + ", ".join(
        f"{s} median {d[0]:+.1f} (IQR {d[1]:+.1f} to {d[2]:+.1f})" for s, d in opt_diff.items()))
    print("each call alone in its millisecond, µs: " + ", ".join(
        f"{s} median {d[0]:.1f} (IQR {d[1]:.1f} to {d[2]:.1f})" for s, d in alone.items()))
    cost = diffs[("zenoh", "off")][0]
    ok_cost = cost <= COST_TARGET_US

    with tempfile.TemporaryDirectory(prefix="psn-bench-zenoh-") as td:
        c = completeness(a.run_s, Path(td))
    ok_all = c["lost"] == 0 and c["unique"] == c["published"] > 0
    ok_lat = c["p50"] <= LATENCY_TARGET_US
    print(f"\ncompleteness: {a.run_s:g} s at 1 kHz on the simulated board: received "
          f"{c['unique']} of {c['published']} estimates ({c['lost']} lost, "
          f"{c['received'] - c['unique']} duplicates, in order: {c['in_order']}); latency from "
          f"t_host_ns p50 {c['p50']:.0f} µs, p99 {c['p99']:.0f} µs, max {c['max']:.0f} µs; "
          f"p50 {c['inside_p50']:.0f} µs of it in the daemon (to the sink's packing), "
          f"{c['transit_p50']:.0f} µs from there to the subscriber's callback")
    verdict = (f"targets: publishing adds at most {COST_TARGET_US:g} µs median per estimate: "
               f"{'met' if ok_cost else 'MISSED'} ({cost:.1f} µs); every estimate received: "
               f"{'met' if ok_all else 'MISSED'}; latency p50 at most {LATENCY_TARGET_US:g} µs: "
               f"{'met' if ok_lat else 'MISSED'} ({c['p50']:.0f} µs)")
    print(verdict)

    if a.markdown is not None:
        from psn_daemon.report_markdown import table, write_benchmark
        rows = [(f"`{v}`", f"{stats[v][0]:.1f}", f"{stats[v][1]:.1f}", f"{stats[v][2]:.1f}")
                for v in VARIANTS]
        drows = [(f"`{p[0]}` − `{p[1]}`", f"{diffs[p][0]:.1f}", f"{diffs[p][2]:.1f} to "
                  f"{diffs[p][3]:.1f}", f"{diffs[p][1]:.1f}") for p in pairs]
        srows = [(s, f"{send_med[s]:.1f}", f"{send_iqr[s][0]:.1f} to {send_iqr[s][1]:.1f}",
                  f"{send_p99[s]:.1f}",
                  f"{opt_diff[s][0]:+.1f} ({opt_diff[s][1]:+.1f} to {opt_diff[s][2]:+.1f})"
                  if s in opt_diff else "",
                  f"{alone[s][0]:.1f} ({alone[s][1]:.1f} to {alone[s][2]:.1f})"
                  if s in alone else "") for s in SENDS]
        body = (
            f"Per-frame loop time (`Pipeline.feed`: decode, EKF, sink hooks), µs: medians over "
            f"{a.rounds} rounds of {a.seconds:g} s at 1 kHz, the pipelines (one per variant) fed "
            f"the same frame every millisecond in rotating order. The Zenoh sink publishes to one "
            f"subscriber in another process over loopback TCP (it received {n_recv} of "
            f"{n_sent} estimates; `zenoh unbatched`: on a session with Zenoh's batching off); "
            f"the stream sink sends on a connected UDP socket to a port that process drains.\n\n"
            + table(("variant", "median µs", "mean µs", "p99 µs"), rows, "lrrr")
            + "\n\nPaired per-frame differences, µs (medians over the rounds):\n\n"
            + table(("difference", "median", "IQR", "mean"), drows, "lrrr")
            + f"\n\n`zenoh` − `off` on the {100 * det_share:.0f} % of frames where the sink "
            f"also published a detail (the loop built the StepDetail, the sink packed and put "
            f"it): median {det[True]:.1f} µs; on the others: {det[False]:.1f} µs."
            + f"\n\nThe sends alone ({DATAGRAM.size} bytes, each once every millisecond in "
            f"rotating order, "
            f"{len(sends)} rounds of {min(a.seconds, 3.0):g} s), µs: `sendto` on an unconnected "
            f"socket, `send` on a connected one (the stream sink's), the daemon's estimate "
            f"publisher's `put`, and the options tried against it: an express publisher, "
            f"Zenoh's batching off, its low-latency transport (both ends), and the daemon's "
            f"put right after a connected send (as the loop issues it behind the stream sink; "
            f"the put timed). Every other millisecond all of them run in rotating order (the "
            f"median, IQR and p99 columns; − `zenoh put`: the option minus the daemon's put of "
            f"the same millisecond, median (IQR)); in the milliseconds between, one call runs "
            f"alone, after a millisecond without it, as the loop's send and put do (last "
            f"column, median (IQR)).\n\n"
            + table(("call", "median", "IQR", "p99", "− `zenoh put`", "alone"), srows,
                    "lrrrrr")
            + f"\n\nCompleteness: `psn-daemon run --sim` of the stationary scenario, "
            f"{a.run_s:g} s at 1 kHz in real time, publishing to a subscriber over loopback "
            f"TCP: {c['unique']} of {c['published']} estimates received by `index` "
            f"({c['lost']} lost, {c['received'] - c['unique']} duplicates); latency from "
            f"`t_host_ns` (the frame's host receive time) to the subscriber's callback: p50 "
            f"{c['p50']:.0f} µs, p99 {c['p99']:.0f} µs, max {c['max']:.0f} µs; of the p50, "
            f"{c['inside_p50']:.0f} µs in the daemon (from `t_host_ns` to the sink's packing, "
            f"`t_send_ns`) and {c['transit_p50']:.0f} µs from there to the callback "
            f"(medians).\n\n"
            f"{verdict[0].upper()}{verdict[1:]}.")
        page = write_benchmark("bench_zenoh", "Publishing on Zenoh: loop cost and completeness",
                               body, a.markdown)
        print(f"wrote {page}")
    return 0 if ok_cost and ok_all and ok_lat else 1


if __name__ == "__main__":
    sys.exit(main())
