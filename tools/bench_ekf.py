#!/usr/bin/env python3
"""Benchmark one EKF predict+update (eqs. (3)-(5)): psn's plain and fast EKF against filterpy.

All implementations run in the same process on the same data: a programmatic fan layout of m
sensors (``psn_daemon.model.layouts.fan_config``) watching the paper's Sec. 4.3 motion at a
jittered 1 kHz. filterpy's ``ExtendedKalmanFilter`` gets the same h(x) and H(x) the plain EKF
uses (``psn_daemon.model.measurement.measure``), and per step the same tau-dependent Phi and Q.
The implementations take turns in rounds over the data so that machine noise hits all alike.

Prints median and p99 per step (µs) and the ratios filterpy / psn. Targets: fast >= 5x filterpy
at m = 4, never slower at m = 64. The ``IEKF(5)`` rows are the same filters with the iterated
update (``filter.update: {iterations: 5, tol_mm: 1e-3, iterate_above_mm: 0.5}``, psn4's
default) on the same data, in its steady state (the first 10 % of the steps, including the
convergence from x0, are dropped as warm-up, as for every row): there the plain steps are
below ``iterate_above_mm`` and the IEKF costs what the plain filter does. The mean number of
linearisations per step and the share of iterated steps are printed below the table.

    .venv/bin/python tools/bench_ekf.py [--steps 2000] [--rounds 5] [--m 4 16 64] [--markdown]
    .venv/bin/python tools/bench_ekf.py --soak 1000000      # P symmetric and PD after 1e6 steps
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

# One BLAS thread for every implementation: with more, small numpy products sometimes wait a
# scheduler quantum for a helper thread on a busy 2-core machine (multi-ms p99 for everyone).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from filterpy.kalman import ExtendedKalmanFilter

from psn_daemon.config.types import PsnConfig
from psn_daemon.estimation.ekf import Ekf
from psn_daemon.estimation.fast_ekf import FastEkf, StepOut
from psn_daemon.estimation.tuning import process_noise, transition
from psn_daemon.model.layouts import fan_config, synthetic_signals
from psn_daemon.model.measurement import SensorArray, measure
from psn_daemon.report_markdown import BENCHMARKS_PAGE, table, write_benchmark

Stepper = Callable[[float, np.ndarray], object]


def _filterpy(cfg: PsnConfig) -> Stepper:
    arr = SensorArray.from_config(cfg)
    f = ExtendedKalmanFilter(dim_x=5, dim_z=arr.m)
    f.x = np.array(cfg.filter.x0, dtype=float)
    f.P = np.diag(cfg.filter.p0).astype(float)
    f.R = np.diag(cfg.r_diag())
    pn = cfg.filter.process_noise

    def hx(x: np.ndarray) -> np.ndarray:
        return measure(x, arr).h

    def HJ(x: np.ndarray) -> np.ndarray:
        return measure(x, arr).H

    last = [math.nan]

    def step(t: float, y: np.ndarray) -> object:
        tau = 0.0 if math.isnan(last[0]) else t - last[0]
        last[0] = t
        if tau > 0.0:
            f.F = transition(tau)
            f.Q = process_noise(pn, tau)
            f.predict()
        f.update(y, HJ, hx)
        return f.x

    return step


#: the iterated update of psn4's default filter
IEKF_UPDATE = {"iterations": 5, "tol_mm": 1e-3, "iterate_above_mm": 0.5}


def _steppers(cfg: PsnConfig, cfg_it: PsnConfig, iters: list[int]) -> dict[str, Stepper]:
    plain = Ekf(cfg)
    fast = FastEkf(cfg)
    fast_full = FastEkf(cfg)
    out = StepOut(len(cfg.sensors))
    plain_it = Ekf(cfg_it)
    fast_it = FastEkf(cfg_it)
    out_it = StepOut(len(cfg.sensors))

    def fast_iterated(t: float, y: np.ndarray) -> object:
        fast_it.step_into(t, y, out_it)
        iters.append(out_it.iterations)
        return out_it

    return {
        "filterpy": _filterpy(cfg),
        "plain": plain.step,
        f"fast[{fast.mode}].step_into": lambda t, y: fast.step_into(t, y, out),
        f"fast[{fast.mode}].step": fast_full.step,
        "plain IEKF(5)": plain_it.step,
        f"fast[{fast.mode}] IEKF(5).step_into": fast_iterated,
    }


def bench(m: int, steps: int, rounds: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Per-step times (µs, warm) of every implementation, and the IEKF's linearisations per
    step over the same warm steps."""
    cfg = fan_config(m)
    cfg_it = fan_config(m, filter_overrides={"update": IEKF_UPDATE})
    t, y, _ = synthetic_signals(cfg, steps * rounds, seed=m)
    iters: list[int] = []
    steppers = _steppers(cfg, cfg_it, iters)
    times: dict[str, list[float]] = {k: [] for k in steppers}
    clock = time.perf_counter_ns
    for r in range(rounds):
        sl = range(r * steps, (r + 1) * steps)
        for name, step in steppers.items():
            acc = times[name]
            for k in sl:
                tk, yk = float(t[k]), y[k]
                t0 = clock()
                step(tk, yk)
                acc.append(clock() - t0)
    its = np.asarray(iters[steps // 10:])
    return {k: np.asarray(v[steps // 10:]) * 1e-3 for k, v in times.items()}, its   # µs


def soak(n: int, m: int = 4) -> int:
    """Run the fast EKF n steps on noisy data and check that P stays symmetric and PD."""
    cfg = fan_config(m)
    chunk = 20_000
    f = FastEkf(cfg)
    out = StepOut(m)
    worst_asym = 0.0
    min_eig = math.inf
    done = 0
    t_chunk, y_chunk, _ = synthetic_signals(cfg, chunk, seed=1)    # reused, shifted in time
    t0 = time.perf_counter()
    while done < n:
        k = min(chunk, n - done)
        t = t_chunk + done * 1e-3
        for i in range(k):
            f.step_into(float(t[i]), y_chunk[i], out)
        P = out.P
        worst_asym = max(worst_asym, float(np.abs(P - P.T).max()))
        min_eig = min(min_eig, float(np.linalg.eigvalsh(P).min()))
        done += k
    dt = time.perf_counter() - t0
    ok = worst_asym == 0.0 and min_eig > 0.0 and np.isfinite(f.P).all()
    print(f"soak: {n} steps, m={m}, {dt:.1f} s ({dt / n * 1e6:.1f} µs/step); "
          f"max |P - P^T| = {worst_asym:.1e}, min eig(P) = {min_eig:.3e}; "
          f"out_of_model={f.n_out_of_model} rejected={f.n_rejected}: {'OK' if ok else 'FAIL'}")
    return 0 if ok else 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000, help="steps per round")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--m", type=int, nargs="+", default=[4, 16, 64])
    ap.add_argument("--soak", type=int, default=0, help="instead: run N steps and check P")
    ap.add_argument("--markdown", type=Path, nargs="?", const=BENCHMARKS_PAGE, default=None,
                    metavar="PATH", help="also write the table into this page's bench_ekf "
                    "section (default docs/benchmarks.md)")
    a = ap.parse_args(argv)
    if a.soak:
        return soak(a.soak)
    rows: list[tuple[object, ...]] = []
    notes: list[str] = []
    # p99 is sensitive to other processes on the machine (the medians much less): show the load.
    print(f"load average at start: {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs; "
          f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}")
    print(f"{'m':>3} {'implementation':<32} {'median µs':>10} {'p99 µs':>9} "
          f"{'filterpy/this (median)':>23} {'(p99)':>7}")
    for m in a.m:
        res, its = bench(m, a.steps, a.rounds)
        fp = res["filterpy"]
        fp_med, fp_p99 = float(np.median(fp)), float(np.percentile(fp, 99))
        for name, v in res.items():
            med, p99 = float(np.median(v)), float(np.percentile(v, 99))
            print(f"{m:>3} {name:<32} {med:>10.1f} {p99:>9.1f} {fp_med / med:>22.2f}x "
                  f"{fp_p99 / p99:>6.2f}x")
            rows.append((m, f"`{name}`", f"{med:.1f}", f"{p99:.1f}", f"{fp_med / med:.2f}x",
                         f"{fp_p99 / p99:.2f}x"))
        iekf = (f"IEKF(5): {its.mean():.2f} linearisations of h per step on average, "
                f"{np.mean(its > 1) * 100:.2f} % of the steps iterated")
        print(f"{m:>3} {iekf}")
        notes.append(f"m = {m}: {iekf}.")
    print(f"load average at end: {os.getloadavg()[0]:.2f}")
    if a.markdown is not None:
        body = "\n".join([
            f"One predict+update per step, µs; medians and p99 over {a.rounds} rounds of "
            f"{a.steps} steps (the first 10 % dropped as warm-up); ratios are filterpy's time "
            "over the row's, measured in the same run. Targets: fast >= 5x filterpy at m = 4, "
            "never slower at m = 64.", "",
            table(("m", "implementation", "median µs", "p99 µs", "filterpy/this (median)",
                   "(p99)"), rows, align="lrrrrr"), "", *(f"- {n}" for n in notes)])
        print(f"wrote {write_benchmark('bench_ekf', 'EKF step: psn against filterpy', body, a.markdown)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
