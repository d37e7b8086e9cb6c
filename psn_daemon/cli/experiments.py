"""``psn-daemon experiments``: the paper's Sec. 4.1-4.3 reproduced in simulation.

Each experiment samples a scenario's world at the filter rate (offline, no board), runs the
EKF over it and scores the result against the paper's figures; a table goes to stdout (and,
with ``--markdown``, into a section of ``docs/experiments.md``) and Fig. 4-6-style plots to
``--out``. The logic lives in :mod:`psn_daemon.experiments`.
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from pathlib import Path

HELP = "reproduce the paper's experiments (Sec. 4.1-4.3) in simulation: table and plots"

log = logging.getLogger(__name__)

#: where the plots go unless --out says otherwise (``out/`` is git-ignored)
DEFAULT_OUT = Path("out") / "experiments"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=DEFAULT_OUT,
                   help=f"folder for the PNG plots (default: {DEFAULT_OUT})")
    p.add_argument("--tuning", choices=("paper", "default", "both"), default="both",
                   help="filter tuning: the config's (default), the paper's Q and R (paper), or both")
    p.add_argument("--config", type=Path, default=None,
                   help="PSN config (default: each scenario's, config/psn4.yaml)")
    p.add_argument("--only", choices=("4.1", "4.2", "4.3"), action="append",
                   help="run only this experiment (repeatable)")
    p.add_argument("--no-plots", action="store_true", help="print the table only")
    p.add_argument("--markdown", type=Path, nargs="?", const=Path("docs/experiments.md"), default=None,
                   metavar="PATH", help="also write the table into this markdown page's experiments "
                   "section, keeping its other sections (default docs/experiments.md)")
    # -- rerun (psn_daemon.viz.offline): --rrd PATH, one .rrd per run (PATH itself if one) --
    from psn_daemon.config.rerun import add_rrd_argument
    add_rrd_argument(p)


def _fmt(v: float, unit: str) -> str:
    if math.isinf(v):
        return "never"
    return f"{v:.3g} {unit}"


MARKDOWN_INTRO = (
    "The paper's experiments (Sec. 4.1-4.3) reproduced in simulation: each runs a shipped "
    "scenario (`config/scenarios/paper_4_*.yaml`) offline through the EKF and scores it against "
    "the paper's figures. `default` is the config's filter tuning, `paper` the paper's Q and R "
    "with its plain EKF update (eq. (5)); the command's exit status reports the default tuning "
    "only. The section below is written by `psn-daemon experiments --markdown`.")


def _write_markdown(path: Path, head: tuple[str, ...], rows: list[tuple[str, ...]],
                    titles: dict[str, str], config: Path | None) -> Path:
    from psn_daemon.report_markdown import table, write_section

    used = "each scenario's (config/psn4.yaml)" if config is None else f"`{config}`"
    sections = "\n".join(f"- {k}: {t}" for k, t in titles.items())
    body = f"Config: {used}.\n\n{sections}\n\n" + table(head, rows)
    return write_section(path, "experiments", "Scores against the paper's figures", body,
                         page_title="The paper's experiments in simulation", intro=MARKDOWN_INTRO)


def run(args: argparse.Namespace) -> int:
    from psn_daemon.config.loader import load_config
    from psn_daemon.experiments.paper import EXPERIMENTS, run_experiment
    from psn_daemon.progress import track

    tunings = ("default", "paper") if args.tuning == "both" else (args.tuning,)
    keys = args.only or list(EXPERIMENTS)
    cfg = load_config(args.config) if args.config is not None else None
    rows: list[tuple[str, ...]] = []
    titles: dict[str, str] = {}
    plots: list[Path] = []
    t0 = time.perf_counter()
    rerun_runs: list = []  # -- rerun --
    ok_default = True
    runs = [(key, tuning) for key in keys for tuning in tunings]
    for key, tuning in track(runs, desc="experiments", unit="run"):
        res = run_experiment(key, tuning=tuning, cfg=cfg)
        titles[key] = res.title
        for m in res.metrics:
            rows.append((key, m.name, m.paper, _fmt(m.value, m.unit),
                         f"<= {_fmt(m.bound, m.unit)}", "pass" if m.passed else "FAIL", tuning))
        if getattr(args, "rrd", None):  # -- rerun: collect the runs for the .rrd --
            rerun_runs.append(res)
        if tuning == "default":
            ok_default &= res.passed
        if not args.no_plots:
            from psn_daemon.experiments.plots import plot_experiment
            plots.append(plot_experiment(res, args.out))
    head = ("sec", "metric", "paper", "ours", "bound", "result", "tuning")
    widths = [max(len(r[i]) for r in (head, *rows)) for i in range(len(head))]
    line = "  ".join(f"{{:<{w}}}" for w in widths)
    print(line.format(*head))
    print(line.format(*("-" * w for w in widths)))
    for r in rows:
        print(line.format(*r))
    print(f"\n{len(keys)} experiment(s) x {len(tunings)} tuning(s) in {time.perf_counter() - t0:.1f} s")
    if args.markdown is not None:
        print(f"wrote {_write_markdown(args.markdown, head, rows, titles, args.config)}")
    if rerun_runs:  # -- rerun: the same logging code as the live view --
        from psn_daemon.viz.offline import write_experiments_rrd
        plots += write_experiments_rrd(args.rrd, rerun_runs, cfg)
    for p in plots:
        print(f"wrote {p}")
    # The exit status reports our default tuning only; the paper preset is shown for comparison.
    return 0 if ok_default or "default" not in tunings else 1
