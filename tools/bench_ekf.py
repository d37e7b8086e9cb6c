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

The object-model rows (``psn_daemon.model.objects``) are the fast filter with another model
in the same rounds: ``plane`` on signals of a plane (eq. (1) of a flat surface whose nearest
point follows the same motion) and ``cylinder_radius`` (the radius as a 6th state, started at
the config's radius) on the cylinder's signals; below the table their median over the fixed
cylinder's fast step, measured in the same run. (The corner has no row: on this moving
target with 1 mV noise its filter loses the object, which would time a lost filter; its
6-state step is the radius model's code.)

The supervisor (``psn_daemon.estimation.supervisor``) is measured beside the fast filter's own
step, on config/psn4.yaml's 4 sensors watching the paper's Sec. 4.3 scenario (sampled offline
by the simulated world): per frame, in one process and in alternating order, one
``Supervisor.step`` (its filter's step included) with what the daemon reads after it
(``published()``, ``time_in_state()``), and one ``FastEkf.step_into`` of a bare filter with the
same tuning on the same frame. Only frames the supervisor spends in TRACKING count. The
supervisor's cost is its time less the bare step's, per frame (paired); target: at most 40 %
of the bare step (median). ``--supervisor-only`` runs just that, ``--profile`` adds a cProfile
of the supervisor's frames.

    .venv/bin/python tools/bench_ekf.py [--steps 2000] [--rounds 5] [--m 4 16 64] [--markdown] [-q]
    .venv/bin/python tools/bench_ekf.py --soak 1000000      # P symmetric and PD after 1e6 steps
    .venv/bin/python tools/bench_ekf.py --supervisor-only [--profile]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

# One BLAS thread for every implementation: with more, small numpy products sometimes wait a
# scheduler quantum for a helper thread on a busy 2-core machine (multi-ms p99 for everyone).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from filterpy.kalman import ExtendedKalmanFilter

from psn_daemon.config.loader import load_config
from psn_daemon.config.types import PsnConfig
from psn_daemon.estimation.ekf import Ekf
from psn_daemon.estimation.fast_ekf import SCALAR_MAX_M, FastEkf, StepOut
from psn_daemon.estimation.tuning import process_noise, transition
from psn_daemon.model.layouts import fan_config, synthetic_signals
from psn_daemon.model.measurement import SensorArray, measure
from psn_daemon.model.objects import CylinderRadius, Plane
from psn_daemon.progress import progress, set_quiet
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


#: the object-model rows: name -> the model (psn_daemon.model.objects), each on its own data
def _models(cfg: PsnConfig) -> dict[str, Any]:
    return {"plane": Plane(), "cylinder_radius": CylinderRadius(radius0=cfg.object.radius)}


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

    steppers: dict[str, Stepper] = {
        "filterpy": _filterpy(cfg),
        "plain": plain.step,
        f"fast[{fast.mode}].step_into": lambda t, y: fast.step_into(t, y, out),
        f"fast[{fast.mode}].step": fast_full.step,
        "plain IEKF(5)": plain_it.step,
        f"fast[{fast.mode}] IEKF(5).step_into": fast_iterated,
    }
    for kind, model in _models(cfg).items():
        f = FastEkf(cfg, model=model)
        o = StepOut(len(cfg.sensors), n_state=model.n_state)
        steppers[f"fast[{f.mode}] {kind}.step_into"] = \
            lambda t, y, f=f, o=o: f.step_into(t, y, o)
    return steppers


def bench(m: int, steps: int, rounds: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Per-step times (µs, warm) of every implementation, and the IEKF's linearisations per
    step over the same warm steps."""
    cfg = fan_config(m)
    cfg_it = fan_config(m, filter_overrides={"update": IEKF_UPDATE})
    t, y, x_true = synthetic_signals(cfg, steps * rounds, seed=m)
    # the plane's rows see a plane: the motion's (q1, q2) as its nearest point, eq. (4) + noise
    arr = SensorArray.from_config(cfg)
    y_plane = np.array([Plane().measure(xk, arr).h for xk in x_true])
    y_plane += np.random.default_rng(m).standard_normal(y_plane.shape)
    iters: list[int] = []
    steppers = _steppers(cfg, cfg_it, iters)
    times: dict[str, list[float]] = {k: [] for k in steppers}
    clock = time.perf_counter_ns
    # one bar per m, closed before its rows are printed; updated per round, outside the timings
    with progress(rounds, desc=f"bench_ekf m={m}", unit="round") as bar:
        for r in range(rounds):
            sl = range(r * steps, (r + 1) * steps)
            for name, step in steppers.items():
                acc = times[name]
                yy = y_plane if " plane." in name else y
                for k in sl:
                    tk, yk = float(t[k]), yy[k]
                    t0 = clock()
                    step(tk, yk)
                    acc.append(clock() - t0)
            bar.update(1)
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
    with progress(n, desc="soak", unit="step", unit_scale=True) as bar:
        while done < n:
            k = min(chunk, n - done)
            t = t_chunk + done * 1e-3
            for i in range(k):
                f.step_into(float(t[i]), y_chunk[i], out)
            P = out.P
            worst_asym = max(worst_asym, float(np.abs(P - P.T).max()))
            min_eig = min(min_eig, float(np.linalg.eigvalsh(P).min()))
            done += k
            bar.update(k)               # per chunk of 20 000 steps: nothing in the step loop
    dt = time.perf_counter() - t0
    ok = worst_asym == 0.0 and min_eig > 0.0 and np.isfinite(f.P).all()
    print(f"soak: {n} steps, m={m}, {dt:.1f} s ({dt / n * 1e6:.1f} µs/step); "
          f"max |P - P^T| = {worst_asym:.1e}, min eig(P) = {min_eig:.3e}; "
          f"out_of_model={f.n_out_of_model} rejected={f.n_rejected}: {'OK' if ok else 'FAIL'}")
    return 0 if ok else 1


#: the supervisor's budget over the fast filter's own step (median of the paired differences)
SUPERVISOR_BOUND = 0.40
ROOT = Path(__file__).resolve().parent.parent


def _supervisor_setup(steps: int, rounds: int) -> tuple[Any, FastEkf, list[float], np.ndarray, int, int]:
    """A supervisor that has tracked for 500 frames of the paper's Sec. 4.3 world at psn4, a
    bare fast filter started from its track, the frames, and the range of frames to time."""
    from psn_daemon.estimation.supervisor import Supervisor
    from psn_daemon.messages import TrackState
    from psn_daemon.sim.scenario import load_scenario
    from psn_daemon.sim.world import World

    cfg = load_config(ROOT / "config" / "psn4.yaml")
    world = World(load_scenario(ROOT / "config" / "scenarios" / "paper_4_3_sinusoid.yaml"), cfg)
    rate = cfg.filter.rate_hz
    t = np.arange(round(world.duration_s * rate)) / rate
    y = world.sample(t[:, None], world.rng())
    sup = Supervisor(cfg)
    # warm-up: until the supervisor has tracked for 500 frames (the object starts beyond range)
    warm = tracked = 0
    while warm < len(t) // 2 and tracked < 500:
        sup.step(float(t[warm]), y[warm])
        warm += 1
        tracked = tracked + 1 if sup.state == TrackState.TRACKING else 0
    n = min(len(t), warm + steps * rounds)
    tr = sup.track
    if tr is None or sup.state != TrackState.TRACKING or n - warm < 1000:
        raise RuntimeError(f"the supervisor is {sup.state.name} after {warm} frames")
    bare = FastEkf(cfg)
    bare.reset(x0=tr.out.x.copy(), P0=tr.out.P.copy())
    bare.t = tr.ekf.t
    return sup, bare, t.tolist(), y, warm, n


def bench_supervisor(steps: int, rounds: int, profile: bool = False) -> dict[str, np.ndarray]:
    """Per-frame times (µs) over the frames the supervisor spent TRACKING.

    Pass 1 (paired, alternating order): ``frame`` (the supervisor's step, ``published()`` and
    ``time_in_state()``) and ``bare`` (a bare fast step on the same frame). Pass 2 (a fresh
    supervisor on the same frames): ``frame2`` and ``inner``, its own filter's step_into timed
    from inside (through a wrapper, which adds its call to ``frame2``), so ``frame2 - inner``
    is the supervisor's bookkeeping alone, whatever work its filter does.
    """
    from psn_daemon.messages import TrackState

    TRK = TrackState.TRACKING
    clock = time.perf_counter_ns
    sup, bare, tl, y, warm, n = _supervisor_setup(steps, rounds)
    out = StepOut(bare.m)
    frame, bare_t = [], []
    prof = None
    if profile:
        import cProfile
        prof = cProfile.Profile()
    for k in range(warm, n):
        tk, yk = tl[k], y[k]
        was = sup.state == TRK
        if k & 1:
            a = clock()
            bare.step_into(tk, yk, out)
            b = clock()
            if prof is not None:
                prof.enable()
            sup.step(tk, yk)
            sup.published()
            sup.time_in_state()
            if prof is not None:
                prof.disable()
            c = clock()
            fk, sk = b - a, c - b
        else:
            a = clock()
            if prof is not None:
                prof.enable()
            sup.step(tk, yk)
            sup.published()
            sup.time_in_state()
            if prof is not None:
                prof.disable()
            b = clock()
            bare.step_into(tk, yk, out)
            c = clock()
            sk, fk = b - a, c - b
        if was and sup.state == TRK:
            frame.append(sk)
            bare_t.append(fk)
    if prof is not None:
        import io
        import pstats
        buf = io.StringIO()
        pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(15)
        print(buf.getvalue())
    sup2, _, tl, y, warm, n = _supervisor_setup(steps, rounds)
    tr = sup2.track
    assert tr is not None
    orig = tr.ekf.step_into
    inner_last = [0]

    def timed(t: float, yy: Any, o: StepOut) -> StepOut:
        a = clock()
        r = orig(t, yy, o)
        inner_last[0] = clock() - a
        return r

    tr.ekf.step_into = timed        # the instance's, for pass 2 only
    frame2, inner = [], []
    for k in range(warm, n):
        tk, yk = tl[k], y[k]
        was = sup2.state == TRK and sup2.track is tr
        a = clock()
        sup2.step(tk, yk)
        sup2.published()
        sup2.time_in_state()
        b = clock()
        if was and sup2.state == TRK and sup2.track is tr:
            frame2.append(b - a)
            inner.append(inner_last[0])
    us = {"frame": frame, "bare": bare_t, "frame2": frame2, "inner": inner}
    return {k: np.asarray(v, dtype=float) * 1e-3 for k, v in us.items()}


#: the recognition bank's budget over the fast filter's own step (ratio of the medians)
BANK_BOUND = 4.0


def bench_bank(steps: int, rounds: int) -> dict[str, np.ndarray]:
    """Per-frame times (µs) of the recognition bank (psn_daemon.estimation.bank, the default
    candidates: cylinder of unknown radius and flat surface) over the frames it spent
    TRACKING a recognised cylinder (the paper's Sec. 4.3 world at psn4, after 500 such
    frames), paired in alternating order with a bare fast step (the paper's cylinder) on the
    same frame: ``bank`` (step + recognise) and ``bare``."""
    import dataclasses

    from psn_daemon.estimation.bank import RecognitionBank, recognise
    from psn_daemon.messages import TrackState
    from psn_daemon.sim.scenario import load_scenario
    from psn_daemon.sim.world import World

    TRK = TrackState.TRACKING
    cfg = load_config(ROOT / "config" / "psn4.yaml")
    world = World(load_scenario(ROOT / "config" / "scenarios" / "paper_4_3_sinusoid.yaml"), cfg)
    rate = cfg.filter.rate_hz
    t = np.arange(round(world.duration_s * rate)) / rate
    y = world.sample(t[:, None], world.rng())
    bcfg = dataclasses.replace(cfg, object=dataclasses.replace(
        cfg.object, model="cylinder_radius", radius=45.0, candidates=("cylinder_radius", "plane")))
    bank = RecognitionBank(bcfg)
    warm = tracked = 0
    while warm < len(t) // 2 and tracked < 500:
        bank.step(float(t[warm]), y[warm])
        warm += 1
        tracked = tracked + 1 if bank.state == TRK else 0
    n = min(len(t), warm + steps * rounds)
    if bank.state != TRK or n - warm < 1000:
        raise RuntimeError(f"the bank is {bank.state.name} after {warm} frames")
    x0, P0 = bank.published()
    bare = FastEkf(cfg)
    bare.reset(x0=x0, P0=P0)
    bare.t = float(t[warm - 1])
    out = StepOut(bare.m)
    clock = time.perf_counter_ns
    tl = t.tolist()
    frame, bare_t = [], []
    for k in range(warm, n):
        tk, yk = tl[k], y[k]
        was = bank.state == TRK
        if k & 1:
            a = clock()
            bare.step_into(tk, yk, out)
            b = clock()
            bank.step(tk, yk)
            recognise(bank)
            c = clock()
            fk, sk = b - a, c - b
        else:
            a = clock()
            bank.step(tk, yk)
            recognise(bank)
            b = clock()
            bare.step_into(tk, yk, out)
            c = clock()
            sk, fk = b - a, c - b
        if was and bank.state == TRK:
            frame.append(sk)
            bare_t.append(fk)
    return {"bank": np.array(frame) / 1e3, "bare": np.array(bare_t) / 1e3}


def bank_report(steps: int, rounds: int) -> tuple[list[tuple[object, ...]], str, bool]:
    """Print the bank's cost beside the bare fast step; rows and a note for markdown."""
    r = bench_bank(steps, rounds)
    b, f = r["bank"], r["bare"]
    ratio = float(np.median(b)) / float(np.median(f))
    ok = ratio <= BANK_BOUND
    print(f"\nrecognition bank at m=4 (psn4.yaml, paper_4_3 world, cylinder_radius + plane), "
          f"{b.size} frames TRACKING")
    rows: list[tuple[object, ...]] = []
    for name, v in (("bare fast step (paper's cylinder)", f),
                    ("bank frame (step + recognise)", b)):
        med, p99 = float(np.median(v)), float(np.percentile(v, 99))
        print(f"    {name:<40} median {med:7.1f} µs   p99 {p99:7.1f} µs")
        rows.append((name, f"{med:.1f}", f"{p99:.1f}"))
    note = (f"bank / bare step = {ratio:.2f}x (ratio of the medians, same run; bound "
            f"{BANK_BOUND:g}x): {'OK' if ok else 'over'}")
    print(f"    {note}")
    return rows, note, ok


def supervisor_report(steps: int, rounds: int, profile: bool) -> tuple[list[tuple[object, ...]], str, bool]:
    """Print the supervisor's cost beside the bare fast step; rows and a note for markdown."""
    r = bench_supervisor(steps, rounds, profile)
    if r["frame"].size == 0 or r["frame2"].size == 0:
        raise RuntimeError("no frame was spent TRACKING")
    over = r["frame"] - r["bare"]
    own = r["frame2"] - r["inner"]
    med_b, med_o, med_own = (float(np.median(v)) for v in (r["bare"], over, own))
    q = np.percentile(over, [25, 75])
    ratio = med_o / med_b
    ok = ratio <= SUPERVISOR_BOUND
    print(f"\nsupervisor at m=4 (psn4.yaml, paper_4_3 world), {over.size} frames TRACKING "
          f"(pass 1, paired and interleaved with the bare step), {own.size} (pass 2):")
    print(f"  {'':<58} {'median µs':>10} {'p99 µs':>9}")
    rows: list[tuple[object, ...]] = []
    for name, v in (("bare fast step_into", r["bare"]),
                     ("supervisor frame (step + published + time_in_state)", r["frame"]),
                     ("supervisor frame - bare step (paired)", over),
                     ("pass 2: its own filter's step_into", r["inner"]),
                     ("pass 2: supervisor frame - its own filter's step", own)):
        med, p99 = float(np.median(v)), float(np.percentile(v, 99))
        print(f"  {name:<58} {med:>10.1f} {p99:>9.1f}")
        rows.append((name, f"{med:.1f}", f"{p99:.1f}"))
    verdict = "OK" if ok else "OVER"
    note = (f"supervisor frame - bare step = {ratio * 100:.0f} % of the bare step (median of the "
            f"paired differences {med_o:.1f} µs, interquartile {q[0]:.1f} to {q[1]:.1f} µs; bare "
            f"step median {med_b:.1f} µs); its bookkeeping alone (pass 2) {med_own:.1f} µs = "
            f"{med_own / med_b * 100:.0f} % of the bare step; target <= "
            f"{SUPERVISOR_BOUND * 100:.0f} %: {verdict}")
    print(f"  {note}")
    return rows, note, ok


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000, help="steps per round")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--m", type=int, nargs="+", default=[4, 16, 64])
    ap.add_argument("--soak", type=int, default=0, help="instead: run N steps and check P")
    ap.add_argument("--supervisor-only", action="store_true",
                    help="only the supervisor's cost beside the fast step")
    ap.add_argument("--bank-only", action="store_true",
                    help="only the recognition bank's cost beside the fast step")
    ap.add_argument("--profile", action="store_true",
                    help="with the supervisor's row: a cProfile of its frames")
    ap.add_argument("--markdown", type=Path, nargs="?", const=BENCHMARKS_PAGE, default=None,
                    metavar="PATH", help="also write the table into this page's bench_ekf "
                    "section (default docs/benchmarks.md)")
    ap.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    a = ap.parse_args(argv)
    set_quiet(a.quiet)
    if a.soak:
        return soak(a.soak)
    if a.bank_only:
        print(f"load average at start: {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
        brows, bnote, ok = bank_report(a.steps, a.rounds)
        if a.markdown is not None:
            print(f"wrote {_write_bank(brows, bnote, a)}")
        return 0 if ok else 1
    if a.supervisor_only:
        print(f"load average at start: {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
        srows, snote, ok = supervisor_report(a.steps, a.rounds, a.profile)
        if a.markdown is not None:
            print(f"wrote {_write_supervisor(srows, snote, a)}")
        return 0 if ok else 1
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
        mode = "scalar" if m <= SCALAR_MAX_M else "vector"
        base = float(np.median(res[f"fast[{mode}].step_into"]))
        ratios = ", ".join(f"{kind} {float(np.median(res[f'fast[{mode}] {kind}.step_into'])) / base:.2f}x"
                           for kind in ("plane", "cylinder_radius"))
        mline = f"object models, median step_into over the fixed cylinder's (same run): {ratios}"
        print(f"{m:>3} {mline}")
        notes.append(f"m = {m}: {mline}.")
    srows, snote, _ = supervisor_report(a.steps, a.rounds, a.profile)
    brows, bnote, _ = bank_report(a.steps, a.rounds)
    print(f"load average at end: {os.getloadavg()[0]:.2f}")
    if a.markdown is not None:
        print(f"wrote {_write_supervisor(srows, snote, a)}")
        print(f"wrote {_write_bank(brows, bnote, a)}")
        body = "\n".join([
            f"One predict+update per step, µs; medians and p99 over {a.rounds} rounds of "
            f"{a.steps} steps (the first 10 % dropped as warm-up); ratios are filterpy's time "
            "over the row's, measured in the same run. Targets: fast >= 5x filterpy at m = 4, "
            "never slower at m = 64.", "",
            table(("m", "implementation", "median µs", "p99 µs", "filterpy/this (median)",
                   "(p99)"), rows, align="lrrrrr"), "", *(f"- {n}" for n in notes)])
        print(f"wrote {write_benchmark('bench_ekf', 'EKF step: psn against filterpy', body, a.markdown)}")
    return 0


def _write_bank(rows: list[tuple[object, ...]], note: str, a: argparse.Namespace) -> Path:
    body = "\n".join([
        "The recognition bank's frame beside the fast filter's own step, µs, at m = 4 "
        "(config/psn4.yaml with object.candidates [cylinder_radius, plane], the paper's "
        "Sec. 4.3 scenario sampled offline): per frame, in one process and in alternating "
        "order, one `RecognitionBank.step` with `recognise()` and one `FastEkf.step_into` of a "
        "bare filter of the paper's cylinder on the same frame; only frames the bank spent "
        f"TRACKING a recognised cylinder, up to {a.rounds} x {a.steps} frames after it had for "
        "500.", "", table(("frame", "median µs", "p99 µs"), rows, align="lrr"), "",
        f"- {note}."])
    return write_benchmark("bench_ekf_bank", "Recognition bank: its cost beside the fast step",
                           body, a.markdown)


def _write_supervisor(rows: list[tuple[object, ...]], note: str, a: argparse.Namespace) -> Path:
    body = "\n".join([
        f"The supervisor's frame beside the fast filter's own step, µs, at m = 4 (config/psn4.yaml, "
        f"the paper's Sec. 4.3 scenario sampled offline): per frame, in one process and in "
        f"alternating order, one `Supervisor.step` (its filter's step included) with "
        f"`published()` and `time_in_state()`, and one `FastEkf.step_into` of a bare filter on "
        f"the same frame; only frames the supervisor spent TRACKING, up to {a.rounds} x {a.steps} "
        f"frames after the warm-up (until it has tracked for 500 frames). The supervisor's own cost "
        f"is the paired difference.", "",
        table(("frame", "median µs", "p99 µs"), rows, align="lrr"), "", f"- {note}."])
    return write_benchmark("bench_ekf_supervisor", "Supervisor: its cost beside the fast step",
                           body, a.markdown)


if __name__ == "__main__":
    sys.exit(main())
