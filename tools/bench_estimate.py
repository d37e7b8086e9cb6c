#!/usr/bin/env python3
"""Offline estimation as a whole process: ``psn-daemon estimate`` against a filterpy script.

Both read the same signals CSV and write an estimates CSV, each started as a fresh process, so
the figures include start-up, reading, the filter and writing. They do not do the same work:

* ``psn-daemon estimate --config config/psn4.yaml`` (the shipped config) runs the supervisor
  over every row: per-sensor presence, the acquisition (a grid search and a few EKFs side by
  side until one dominates), then one EKF while TRACKING with its consistency checks; it writes
  every column of docs/filter.md § Offline estimation (the state, P's diagonal, NIS, n_used,
  the track state and its age among them);
* ``peer``: a plain script a user would write, with the :mod:`csv` module in and out and
  filterpy's ``ExtendedKalmanFilter`` with the same model, eqs. (1)-(5): h and H of eqs. (1),
  (2) through ^Si T_G in numpy, Phi of eq. (3) and the config's Q (``cwna``) for each row's tau,
  R = the sensors' noise_var, the config's x0 and P0: one filter from x0, no supervision (it
  reports a state whether or not an object is there). It does not iterate the update (psn4
  iterates only its acquisition steps), needs every cell filled, as the input is, and writes
  the 13 columns it has (no track state).

So the ratio counts psn's supervision against a peer that has none; the object is in front
from the first row, so the supervisor spends almost every row TRACKING (one EKF step plus its
checks), which is its steady-state cost.

The input is the simulated world (``psn_daemon.sim.world``, the paper's Sec. 4.3 sinusoid
scenario stretched to ``--rows`` rows at a jittered 1 kHz, the truth model of Fig. 2 with noise
and ADC steps), 4 sensors. The two take turns for ``--repeats`` rounds (the order alternates
each round) after one untimed run each; the tool prints median wall times, the per-row time,
and the median of the per-round ratios peer/psn with their range. It also checks that the two
outputs agree once both have converged. Target: ratio >= 5.

``--breakdown`` adds where psn's time goes, in this process on the same input: start-up (the
whole process on a 10-row file, CPU time), reading, the supervisor's steps by the state they
start in with its filters' own steps among them, and formatting (``child=False``), each timed
by a wrapper around the function in this thread's CPU time (``time.thread_time``, so other
processes on a busy machine do not count; the filter timer's own cost, calibrated, is taken
out of the supervisor's share and the steps' timers' out of the rest: the rows' assembly and
the loop).

    .venv/bin/python tools/bench_estimate.py [--rows 60000] [--repeats 5] [--breakdown]
                                             [--markdown [PATH]]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from psn_daemon.config import load_config
from psn_daemon.config.types import PsnConfig
from psn_daemon.progress import progress
from psn_daemon.report_markdown import BENCHMARKS_PAGE, table, write_benchmark
from psn_daemon.sim.scenario import loads_scenario
from psn_daemon.sim.world import World

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config" / "psn4.yaml"
SCENARIO = ROOT / "config" / "scenarios" / "paper_4_3_sinusoid.yaml"
TARGET = 5.0

PEER = r'''
"""filterpy EKF over a signals CSV, csv module in and out: eqs. (1)-(5) of the paper."""
import csv
import json
import sys

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

params_path, in_path, out_path = sys.argv[1:4]
with open(params_path) as fh:
    P = json.load(fh)
names = P["names"]
m = len(names)
sx, sy = np.array(P["x"]), np.array(P["y"])
ca, sa = np.cos(P["alpha"]), np.sin(P["alpha"])
b1, b2, b3, b4 = (np.array(v) for v in zip(*P["beta"]))
r = P["radius"]
qa, qb, ql = P["accel_psd"][0], P["accel_psd"][1], P["lambda_psd"]


def h_and_H(x):
    """Eqs. (1), (2) through ^Si T_G: h (mV) and its Jacobian H (m x 5) at the state x."""
    dx, dy = x[0] - sx, x[2] - sy
    u = -sa * dx + ca * dy                     # lateral offset in each sensor's frame
    w = ca * dx + sa * dy                      # range along each line of sight
    root = np.sqrt(r * r - u * u)
    theta = np.arcsin(u / r)
    base = w - root + b4                       # d + beta4
    g = b1 * base ** -b2
    c = np.cos(b3 * theta)
    h = x[4] * g * c
    dh_dd = -b2 * h / base
    dh_du = -x[4] * g * b3 * np.sin(b3 * theta) / root + dh_dd * u / root
    H = np.zeros((m, 5))
    H[:, 0] = -sa * dh_du + ca * dh_dd
    H[:, 2] = ca * dh_du + sa * dh_dd
    H[:, 4] = g * c
    return h, H


ekf = ExtendedKalmanFilter(dim_x=5, dim_z=m)
ekf.x = np.array(P["x0"], dtype=float)
ekf.P = np.diag(P["P0"])
ekf.R = np.diag(P["R"])
with open(in_path, newline="") as fi, open(out_path, "w", newline="") as fo:
    rows = csv.reader(fi)
    head = [c.strip() for c in next(rows)]
    ti = head.index("t")
    ci = [head.index(n) for n in names]
    out = csv.writer(fo, lineterminator="\n")
    out.writerow(["t", "q1", "q1_dot", "q2", "q2_dot", "lambda", "var_q1", "var_q1_dot",
                  "var_q2", "var_q2_dot", "var_lambda", "nis", "n_used"])
    t_prev = None
    for row in rows:
        t = float(row[ti])
        z = np.array([float(row[c]) for c in ci])
        if t_prev is not None and t > t_prev:  # eq. (3): constant velocity over tau, CWNA Q
            tau = t - t_prev
            F = np.eye(5)
            F[0, 1] = F[2, 3] = tau
            t2 = tau * tau
            blk = np.array([[t2 * tau / 3, t2 / 2], [t2 / 2, tau]])
            Q = np.zeros((5, 5))
            Q[0:2, 0:2] = qa * blk
            Q[2:4, 2:4] = qb * blk
            Q[4, 4] = ql * tau
            ekf.F, ekf.Q = F, Q
            ekf.predict()
        t_prev = t
        h, H = h_and_H(ekf.x)                  # eq. (5), linearised at the prior
        ekf.update(z, lambda x, H=H: H, lambda x, h=h: h)
        nis = float(ekf.y @ ekf.SI @ ekf.y)
        out.writerow([repr(t), *map(repr, ekf.x.tolist()), *map(repr, np.diag(ekf.P).tolist()),
                      repr(nis), m])
'''


def write_signals(path: Path, rows: int) -> None:
    """``rows`` rows of the 4 sensors' signals (mV) at a jittered 1 kHz from the simulated world."""
    text = re.sub(r"(?m)^duration_s: .*$", f"duration_s: {rows / 1000.0 + 1.0}",
                  SCENARIO.read_text())
    world = World(loads_scenario(text, source=str(SCENARIO), base_dir=SCENARIO.parent))
    rng = world.rng()
    t = np.round(np.arange(rows) * 1e-3 + rng.uniform(0.0, 5e-5, rows), 7)
    y = world.sample(t[:, None], rng)
    with path.open("w") as fh:
        fh.write(",".join(["t", *world.sensor_names]) + "\n")
        fh.writelines(",".join(map(repr, r)) + "\n" for r in np.column_stack((t, y)).tolist())


def peer_params(cfg: PsnConfig) -> dict[str, object]:
    """What the peer script needs of the config (mm, rad, mV)."""
    pn = cfg.filter.process_noise
    if pn.model != "cwna":
        raise SystemExit(f"the peer implements Q model cwna, the config has {pn.model}")
    return {"names": list(cfg.sensor_names), "x": [s.x for s in cfg.sensors],
            "y": [s.y for s in cfg.sensors], "alpha": [s.alpha for s in cfg.sensors],
            "beta": [[float(b) for b in s.beta] for s in cfg.sensors],
            "radius": cfg.object.radius, "accel_psd": list(pn.accel_psd),
            "lambda_psd": pn.lambda_psd, "x0": [float(v) for v in cfg.filter.x0],
            "P0": [float(v) for v in cfg.filter.p0], "R": cfg.r_diag().tolist()}


def psn_command() -> list[str]:
    exe = Path(sys.executable).with_name("psn-daemon")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "psn_daemon.cli.main"]


def timed(cmd: list[str]) -> tuple[float, float]:
    """Run ``cmd`` to completion: its wall time and the CPU time (user + system) of it and
    every process it waited for (s). Exits on failure."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True)
    dt = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({p.returncode}):\n{p.stderr}")
    return dt, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def agreement(a: Path, b: Path) -> tuple[float, float]:
    """Largest |q1| or |q2| difference (mm) between psn's estimates CSV ``a`` and the peer's
    ``b`` over their second half, at psn's TRACKING rows; and the share of those rows that
    are TRACKING."""
    x = np.loadtxt(a, delimiter=",", skiprows=1, usecols=(1, 3, 13))
    y = np.loadtxt(b, delimiter=",", skiprows=1, usecols=(1, 3))
    half = len(x) // 2
    tracking = x[half:, 2] == 2                        # TrackState.TRACKING
    if not tracking.any():
        return math.nan, 0.0
    d = np.abs(x[half:, :2] - y[half:])[tracking]
    return float(d.max()), float(tracking.mean())


def _timer_cost() -> float:
    """What a timing wrapper adds to its caller's time beyond what it reports (s per call):
    a loop of wrapped no-ops less their reported time, median of 5 x 20 000 calls."""
    clock = time.thread_time
    acc = [0.0]

    def noop() -> None:
        return None

    def wrapped() -> None:
        a = clock()
        noop()
        acc[0] += clock() - a

    costs = []
    for _ in range(5):
        acc[0] = 0.0
        a = clock()
        for _ in range(20000):
            wrapped()
        # the loop's time less what the wrapper reported: its timer and its own call
        costs.append((clock() - a - acc[0]) / 20000)
    return statistics.median(costs)


def breakdown(cfg: PsnConfig, inp: Path, small: Path, out: Path) -> list[tuple[str, float]]:
    """Where ``psn-daemon estimate``'s CPU time goes on ``inp``: (part, seconds) rows, the
    whole run last. Start-up is the whole process on ``small`` (median of 3, CPU time); the
    rest is :func:`~psn_daemon.offline.estimate.estimate_csv` in this process with timers
    wrapped around the reader, ``Supervisor.step`` (by the state a step starts in),
    ``FastEkf.step_into`` (every filter the supervisor runs) and the formatting."""
    from psn_daemon.estimation import supervisor as sup_mod
    from psn_daemon.estimation.fast_ekf import FastEkf
    from psn_daemon.messages import TrackState
    from psn_daemon.offline import estimate as est_mod
    from psn_daemon.offline import signals_csv

    clock = time.thread_time
    cpu = sorted(timed([*psn_command(), "--quiet", "estimate", "-c", str(CONFIG), "-i",
                        str(small), "-o", str(out)])[1] for _ in range(3))[1]
    acc: dict[str, float] = {"read": 0.0, "filter": 0.0, "format": 0.0, "calls": 0,
                             "steps": 0}
    by_state = {s: 0.0 for s in TrackState}
    orig_step, orig_into = sup_mod.Supervisor.step, FastEkf.step_into
    orig_read, orig_fmt = est_mod.iter_signal_blocks, signals_csv.format_rows

    def step(self: Any, t: float, y: Any) -> Any:
        s0 = self.state
        a = clock()
        r = orig_step(self, t, y)
        by_state[s0] += clock() - a
        acc["steps"] += 1
        return r

    def step_into(self: Any, t: float, y: Any, o: Any) -> Any:
        a = clock()
        r = orig_into(self, t, y, o)
        acc["filter"] += clock() - a
        acc["calls"] += 1
        return r

    def read(*args: Any, **kw: Any) -> Any:
        it = orig_read(*args, **kw)
        while True:
            a = clock()
            try:
                block = next(it)
            except StopIteration:
                acc["read"] += clock() - a
                return
            acc["read"] += clock() - a
            yield block

    def fmt(*args: Any, **kw: Any) -> str:
        a = clock()
        r = orig_fmt(*args, **kw)
        acc["format"] += clock() - a
        return r

    t0 = clock()
    est_mod.estimate_csv(cfg, inp, out, quiet=True, child=False)
    plain = clock() - t0
    try:
        sup_mod.Supervisor.step, FastEkf.step_into = step, step_into    # type: ignore[method-assign]
        est_mod.iter_signal_blocks, signals_csv.format_rows = read, fmt  # type: ignore[assignment]
        t0 = clock()
        est_mod.estimate_csv(cfg, inp, out, quiet=True, child=False)
        total = clock() - t0
    finally:
        sup_mod.Supervisor.step, FastEkf.step_into = orig_step, orig_into  # type: ignore[method-assign]
        est_mod.iter_signal_blocks, signals_csv.format_rows = orig_read, orig_fmt  # type: ignore[assignment]
    steps = sum(by_state.values())
    cost = _timer_cost()
    own = steps - acc["filter"] - acc["calls"] * cost
    rows = [("start-up (10-row file, whole process)", cpu), ("reading the CSV", acc["read"])]
    rows += [(f"supervisor steps from {s.name}", v) for s, v in by_state.items()]
    rows += [("  of which its filters' steps (step_into)", acc["filter"]),
             ("  of which the supervisor's own work", own),
             ("formatting the estimates (in this process)", acc["format"]),
             ("the timers' own cost (calibrated)", (acc["calls"] + acc["steps"]) * cost),
             ("the rest (rows' assembly, the loop)",
              total - acc["read"] - steps - acc["format"] - acc["steps"] * cost),
             ("in-process run with the timers", total),
             ("in-process run without them", plain)]
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=60000, help="rows of the signals CSV")
    ap.add_argument("--repeats", type=int, default=5, help="timed rounds (each runs both)")
    ap.add_argument("--breakdown", action="store_true",
                    help="also: where psn's CPU time goes (in this process, timed by wrappers)")
    ap.add_argument("--markdown", type=Path, nargs="?", const=BENCHMARKS_PAGE, default=None,
                    metavar="PATH", help="also write the table into this page's bench_estimate "
                    "section (default docs/benchmarks.md)")
    a = ap.parse_args(argv)
    cfg = load_config(CONFIG)
    with tempfile.TemporaryDirectory(prefix="bench_estimate.") as tmp:
        d = Path(tmp)
        inp, peer = d / "signals.csv", d / "peer.py"
        write_signals(inp, a.rows)
        peer.write_text(PEER)
        (d / "params.json").write_text(json.dumps(peer_params(cfg)))
        cmds = {
            "psn-daemon estimate": [*psn_command(), "--quiet", "estimate", "-c", str(CONFIG),
                                    "-i", str(inp), "-o", str(d / "psn.csv")],
            "filterpy + csv (peer)": [sys.executable, str(peer), str(d / "params.json"),
                                      str(inp), str(d / "peer.csv")],
        }
        names = list(cmds)
        print(f"{a.rows} rows of {len(cfg.sensors)} sensors ({inp.stat().st_size / 1e6:.1f} MB); load "
              f"average at start {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
        for cmd in cmds.values():                            # warm-up: caches, .pyc files
            timed(cmd)
        diff_mm, tracked = agreement(d / "psn.csv", d / "peer.csv")
        times: dict[str, list[float]] = {n: [] for n in names}
        cpu: dict[str, list[float]] = {n: [] for n in names}
        with progress(a.repeats, desc="bench_estimate", unit="round") as bar:
            for k in range(a.repeats):
                for n in names if k % 2 == 0 else names[::-1]:
                    wall, used = timed(cmds[n])
                    times[n].append(wall)
                    cpu[n].append(used)
                bar.update(1)
        parts: list[tuple[str, float]] = []
        if a.breakdown:
            small = d / "small.csv"
            write_signals(small, 10)
            parts = breakdown(cfg, inp, small, d / "breakdown.csv")
    psn, ref = names
    ratios = [p / s for p, s in zip(times[ref], times[psn], strict=True)]
    ratio = statistics.median(ratios)
    cpu_ratio = statistics.median(cpu[ref]) / statistics.median(cpu[psn])
    rows: list[tuple[object, ...]] = []
    for n in names:
        med = statistics.median(times[n])
        rows.append((f"`{n}`", f"{med:.2f}", f"{min(times[n]):.2f}-{max(times[n]):.2f}",
                     f"{med / a.rows * 1e6:.1f}", f"{statistics.median(times[ref]) / med:.2f}x",
                     f"{statistics.median(cpu[n]):.2f}"))
    verdict = "met" if ratio >= TARGET else "NOT met"
    summary = (f"peer/psn wall time per round: median {ratio:.2f}x (range {min(ratios):.2f}x-"
               f"{max(ratios):.2f}x over {a.repeats} rounds); target >= {TARGET:g}x: {verdict}; "
               f"CPU time (psn's includes its formatting child): {cpu_ratio:.2f}x")
    agree = (f"the two outputs agree to {diff_mm:.3g} mm in q1 and q2 over the second half "
             f"of the rows, where psn is TRACKING ({100 * tracked:.1f} % of them)")
    header = ("process", "median s", "range s", "µs per row", "peer/this", "CPU s")
    print(f"{header[0]:<24} {header[1]:>9} {header[2]:>12} {header[3]:>11} {header[4]:>10} "
          f"{header[5]:>6}")
    for r in rows:
        print(f"{str(r[0]).strip('`'):<24} {r[1]:>9} {r[2]:>12} {r[3]:>11} {r[4]:>10} {r[5]:>6}")
    print(summary)
    print(agree)
    brows = [(name, f"{v:.3f}", f"{v / a.rows * 1e6:.1f}") for name, v in parts]
    if parts:
        print(f"\nwhere psn's time goes ({a.rows} rows; µs per row over all rows):")
        for r in brows:
            print(f"  {r[0]:<46} {r[1]:>7} s {r[2]:>7}")
    print(f"load average at end {os.getloadavg()[0]:.2f}")
    if a.markdown is not None:
        body = "\n".join([
            f"Whole processes on {a.rows} rows of {len(cfg.sensors)} sensors (simulated world, "
            "Sec. 4.3 sinusoid, jittered 1 kHz): start-up, reading, the filter and writing. "
            "psn runs the supervisor (presence, acquisition, the track's checks) around its "
            "EKF and writes the track state; the filterpy peer runs one unsupervised EKF "
            "from x0. "
            f"Wall times over {a.repeats} interleaved rounds after one untimed run each; "
            "peer/this is the ratio of the medians, the summary the median of the per-round "
            "ratios; CPU s is user + system time, a formatting child's included (it runs "
            f"beside the filter when a second core is free). Target: >= {TARGET:g}x.", "",
            table(header, rows, align="lrrrrr"), "", f"- {summary}.", f"- {agree}."])
        if parts:
            body += "\n".join([
                "", "", "Where psn's time goes (`--breakdown`): start-up is the whole process "
                "on a 10-row file (CPU time); the rest is one run of `estimate_csv` in the "
                "tool's process on the same input, formatting in that process, each part timed "
                "by a wrapper, all in CPU time (the timers' own cost, calibrated on a wrapped "
                "no-op, is taken out of the supervisor's share and of the rest).", "",
                table(("part", "CPU s", "µs per row"), brows, align="lrr")])
        path = write_benchmark("bench_estimate", "Offline estimation: psn-daemon estimate "
                               "against filterpy", body, a.markdown)
        print(f"wrote {path}")
    return 0 if math.isfinite(ratio) else 1


if __name__ == "__main__":
    sys.exit(main())
