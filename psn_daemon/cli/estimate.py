"""``psn-daemon estimate --config C --input signals.csv --output estimates.csv``.

Runs the supervisor and its EKFs (eqs. (3)-(5)) offline over a CSV of calibrated signals and
writes one estimate per input row, with its track state. Formats: docs/filter.md § Offline
estimation.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = ("run the supervised EKF offline over a CSV of calibrated signals and write the "
        "estimates and track states as CSV")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", "-c", type=Path, required=True, help="the psn YAML config")
    p.add_argument("--input", "-i", type=Path, required=True,
                   help="signals CSV: column t (s) and one column per sensor (mV)")
    p.add_argument("--output", "-o", type=Path, required=True,
                   help="estimates CSV to write (replaced only when the run succeeds)")


def run(args: argparse.Namespace) -> int:
    from psn_daemon.config import load_config
    from psn_daemon.offline.estimate import estimate_csv

    cfg = load_config(args.config)
    try:
        s = estimate_csv(cfg, args.input, args.output)
    except OSError as exc:
        print(f"psn-daemon estimate: error: cannot write {args.output}: "
              f"{exc.strerror or exc}", file=sys.stderr)
        return 2
    print(f"psn-daemon estimate: {s.rows} estimates written to {args.output} "
          f"({s.tracking_rows} TRACKING; track changes: {s.transitions}, acquisitions: "
          f"{s.acquisitions}, reacquisitions: {s.reacquisitions}; out of model: "
          f"{s.n_out_of_model} sensor-samples, gated: {s.n_gated}, rows without update: "
          f"{s.no_update_rows}, rejected updates: {s.n_rejected}, restarts after gaps: "
          f"{s.n_resets})", file=sys.stderr)
    return 0
