"""``psn-daemon calibrate``: fit eq. (1) per sensor to a calibration sweep (paper Sec. 2.2) and
write a ``psn-calibration/1`` file that a config merges with ``calibration: FILE``.

The sweep is a CSV (format in docs/calibration.md) or is captured through the daemon's board
link from the simulated board's calibration-sweep scenario (``--capture --sim SCENARIO``).
Nothing is written unless every sensor's fit succeeded.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from psn_daemon.errors import InputError

if TYPE_CHECKING:
    from psn_daemon.calibration.fit import CalibrationResult

HELP = "fit the sensor model eq. (1) to a calibration sweep and write a calibration file"

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("sweep", nargs="?", metavar="SWEEP",
                   help="sweep CSV (sensor,u,w,signal ...; see docs/calibration.md)")
    p.add_argument("--config", required=True, metavar="C",
                   help="the PSN config (sensor names and poses, cylinder radius)")
    p.add_argument("--out", metavar="FILE", help="calibration file to write (YAML)")
    p.add_argument("--loss", choices=("soft_l1", "huber", "linear"), default="soft_l1",
                   help="least-squares loss (default soft_l1, robust)")
    p.add_argument("--f-scale-mv", type=float, default=None, metavar="MV",
                   help="soft margin of the robust loss in mV (default: 3x the robust residual spread)")
    p.add_argument("--fit-region", choices=("calibrated", "all"), default="calibrated",
                   help="fit the calibrated region only (default) or all points, as the paper")
    p.add_argument("--theta-max-deg", type=float, default=65.0,
                   help="calibrated region: |theta| <= this (default 65, the paper's Fig. 2)")
    p.add_argument("--d-min-mm", type=float, default=10.0,
                   help="calibrated region: d >= this (default 10 mm, the paper's Fig. 2)")
    p.add_argument("--lambda", dest="lam", type=float, default=1.0,
                   help="reflectance gain of the calibration surface (default 1: white paper)")
    p.add_argument("--max-nfev", type=int, default=None, metavar="N",
                   help="cap on model evaluations per least-squares run (default: scipy's)")
    p.add_argument("--plots", metavar="DIR", help="write the Fig. 2 error projections as PNGs here")
    p.add_argument("--rrd", metavar="FILE", help="also log the Fig. 2 projections to this rerun file")
    p.add_argument("--capture", action="store_true",
                   help="capture the sweep through the board link instead of reading SWEEP")
    p.add_argument("--sim", metavar="SCENARIO", action="append",
                   help="with --capture: run the simulated board on this calibration-sweep scenario "
                        "(repeat for one sweep per sensor; the sweeps are concatenated)")
    p.add_argument("--port", metavar="DEV", help="with --capture: a board's serial port (instead of --sim)")
    p.add_argument("--capture-to", metavar="CSV", help="with --capture: also save the captured sweep as CSV")


def run(args: argparse.Namespace) -> int:
    from psn_daemon.calibration.calfile import write_calibration
    from psn_daemon.calibration.fit import CalibrationResult, FitOptions, fit_sensor
    from psn_daemon.calibration.sweep import read_sweep_csv, write_sweep_csv
    from psn_daemon.config.loader import load_config
    from psn_daemon.progress import track

    cfg = load_config(args.config)
    if args.capture:
        if args.sweep:
            raise InputError("give either a SWEEP file or --capture, not both")
        from psn_daemon.calibration.capture import capture_sweep
        sweep = capture_sweep(cfg, scenario=args.sim, port=args.port)
        if args.capture_to:
            write_sweep_csv(sweep, args.capture_to, comment=f"captured by psn-daemon calibrate "
                            f"--capture ({sweep.source})")
            print(f"wrote sweep {args.capture_to}")
    else:
        if not args.sweep:
            raise InputError("give a SWEEP csv file, or --capture with --sim SCENARIO")
        if args.sim or args.capture_to or args.port:
            raise InputError("--sim, --port and --capture-to need --capture")
        sweep = read_sweep_csv(args.sweep, cfg)
    if not args.out:
        if args.capture and args.capture_to:
            return 0
        raise InputError("--out FILE is required (where to write the calibration)")
    for name, v, lo in (("--theta-max-deg", args.theta_max_deg, 0.0), ("--d-min-mm", args.d_min_mm, 0.0),
                        ("--lambda", args.lam, 0.0)):
        if not (math.isfinite(v) and v > lo):
            raise InputError(f"{name} must be a positive number, got {v}")
    if args.max_nfev is not None and args.max_nfev < 1:
        raise InputError(f"--max-nfev must be at least 1, got {args.max_nfev}")
    if args.f_scale_mv is not None and not (math.isfinite(args.f_scale_mv) and args.f_scale_mv > 0):
        raise InputError(f"--f-scale-mv must be a positive number of mV, got {args.f_scale_mv}")

    opts = FitOptions(loss=args.loss, f_scale_mv=args.f_scale_mv, fit_region=args.fit_region,
                      theta_max_deg=args.theta_max_deg, d_min_mm=args.d_min_mm, lam=args.lam,
                      max_nfev=args.max_nfev)
    # One sensor at a time (as fit_sweep does), so that a terminal shows the fit's progress.
    fits = tuple(fit_sensor(s, cfg.object.radius, opts)
                 for s in track(sweep.sensors, desc="fit eq. (1)", unit="sensor"))
    result = CalibrationResult(fits=fits, options=opts, radius=cfg.object.radius,
                               source=sweep.source)
    print(format_report(result))
    out = write_calibration(result, args.out, sweep=str(sweep.source), config=str(args.config))
    print(f"wrote {out}; add `calibration: {_rel(out, Path(args.config).parent)}` to the config")
    if args.plots:
        from psn_daemon.calibration.plots import write_fig2_pngs
        for p in write_fig2_pngs(result, args.plots):
            print(f"wrote {p}")
    if args.rrd:
        from psn_daemon.calibration.plots import log_fig2_rerun
        print(f"wrote {log_fig2_rerun(result, args.rrd)}")
    sys.stdout.flush()
    return 0


def _rel(p: Path, base: Path) -> str:
    try:
        return str(p.resolve().relative_to(base.resolve()))
    except ValueError:
        return str(p.resolve())


def format_report(result: CalibrationResult) -> str:
    """A plain-text table of the fitted parameters, their standard errors and residuals."""
    o = result.options
    lines = [f"eq. (1) fit, {o.loss} loss, fitted region: {o.fit_region}; calibrated region "
             f"|theta| <= {o.theta_max_deg:g} deg, d >= {o.d_min_mm:g} mm; residual = data - model"]
    for f in result.fits:
        sc = f.screening
        lines.append(
            f"{f.name}: {sc.n_fit} points fitted of {sc.n_total} (dropped: {sc.n_lateral} |u|>=r, "
            f"{sc.n_contact} d<=0, {sc.n_saturated} saturated, {sc.n_non_finite} non-finite, "
            f"{sc.n_domain} d+beta4<=0; {sc.n_outside_region} outside the fitted region)")
        for k, v, e, unit in zip(("beta1", "beta2", "beta3", "beta4"), f.beta, f.stderr,
                                 ("mV*mm^beta2", "", "", "mm"), strict=True):
            lines.append(f"    {k} = {v:.6g} +- {e:.2g} {unit}".rstrip())
        for k, s in f.stats.items():
            lines.append(f"    residual {k:>14}: n={s.n:6d} rms={s.rms_mv:9.4g} mV  "
                         f"mean={s.mean_mv:9.4g} mV  max|e|={s.max_abs_mv:9.4g} mV")
        lines.append(f"    noise_var = {f.noise_var:.4g} mV^2" +
                     (f"   WARNING: at a bound: {', '.join(f.at_bound)}" if f.at_bound else ""))
    return "\n".join(lines)
