"""``psn-daemon experiments``: the paper's Sec. 4.1-4.3 reproduced in simulation, the
supervisor's checks, and recognition among object models.

Each experiment samples a scenario's world at the filter rate (offline, no board), runs the
EKF over it (and the supervisor over it, as a third row set) and scores the result against the
paper's figures; the supervisor's scenarios are scored against its own bounds
(:mod:`psn_daemon.experiments.supervisor`), and the object scenarios through the recognition
bank against the object models' bounds (:mod:`psn_daemon.experiments.recognition`). Tables go
to stdout (and, with ``--markdown``, into sections of ``docs/experiments.md``) and Fig.
4-6-style plots to ``--out``. The logic lives in :mod:`psn_daemon.experiments`.
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from psn_daemon.config.types import PsnConfig
    from psn_daemon.experiments.recognition import RecognitionReport
    from psn_daemon.experiments.supervisor import Check, SupervisorReport

HELP = ("reproduce the paper's experiments (Sec. 4.1-4.3) in simulation, and score the "
        "supervisor and recognition: tables and plots")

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
    p.add_argument("--only", choices=("4.1", "4.2", "4.3", "supervisor", "recognition"),
                   action="append", help="run only this experiment, or only the supervisor's "
                   "checks, or only recognition's (repeatable)")
    p.add_argument("--no-plots", action="store_true", help="print the table only")
    p.add_argument("--markdown", type=Path, nargs="?", const=Path("docs/experiments.md"), default=None,
                   metavar="PATH", help="also write the table into this markdown page's experiments "
                   "section, keeping its other sections (default docs/experiments.md)")
    # -- rerun (psn_daemon.view.offline): --rrd PATH, one .rrd per run (PATH itself if one) --
    from psn_daemon.config.rerun import add_rrd_argument
    add_rrd_argument(p)


def _fmt(v: float, unit: str) -> str:
    if math.isinf(v):
        return "never"
    if not unit and float(v).is_integer():
        return f"{int(v)}"      # a count
    return f"{v:.3g} {unit}"


MARKDOWN_INTRO = (
    "The paper's experiments (Sec. 4.1-4.3) reproduced in simulation: each runs a shipped "
    "scenario (`config/scenarios/paper_4_*.yaml`) offline through the EKF and scores it against "
    "the paper's figures. `default` is the config's filter tuning, `paper` the paper's Q and R "
    "with its plain EKF update (eq. (5)), `supervised` the default tuning run through the "
    "supervisor, which starts the filter (from the experiment's initial state as its prior) "
    "once it sees the object and publishes the estimate. The supervisor's own checks follow. "
    "The command's exit status reports the default and supervised rows and the supervisor's "
    "checks. The sections below are written by `psn-daemon experiments --markdown`.")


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
    only = args.only or [*EXPERIMENTS, "supervisor", "recognition"]
    keys = [k for k in only if k in EXPERIMENTS]
    cfg = load_config(args.config) if args.config is not None else None
    rows: list[tuple[str, ...]] = []
    titles: dict[str, str] = {}
    plots: list[Path] = []
    t0 = time.perf_counter()
    rerun_runs: list = []  # -- rerun --
    ok_default = True
    runs = [(key, tuning) for key in keys for tuning in tunings]
    # the supervisor starts the filter: the default tuning again, through it
    runs += [(key, "supervised") for key in keys if "default" in tunings]
    for key, tuning in track(runs, desc="experiments", unit="run"):
        sup = tuning == "supervised"
        res = run_experiment(key, tuning="default" if sup else tuning, cfg=cfg, supervised=sup)
        titles[key] = res.title
        for m in res.metrics:
            rows.append((key, m.name, m.paper, _fmt(m.value, m.unit),
                         f"<= {_fmt(m.bound, m.unit)}", "pass" if m.passed else "FAIL", tuning))
        if getattr(args, "rrd", None) and not sup:  # -- rerun: collect the runs for the .rrd --
            rerun_runs.append(res)
        if tuning in ("default", "supervised"):
            ok_default &= res.passed
        if not args.no_plots and not sup:
            from psn_daemon.experiments.plots import plot_experiment
            plots.append(plot_experiment(res, args.out))
    head = ("sec", "metric", "paper", "ours", "bound", "result", "tuning")
    if rows:
        rows.sort(key=lambda r: r[0])      # stable: each experiment's tunings stay in order
        _print_table(head, rows)
        print(f"\n{len(keys)} experiment(s) x {len(tunings) + ('default' in tunings)} run(s) in "
              f"{time.perf_counter() - t0:.1f} s")
    report = None
    if "supervisor" in only:
        report = _supervisor(cfg)
        ok_default &= report.passed
    rec = None
    if "recognition" in only:
        rec = _recognition(cfg)
        ok_default &= rec.paper_passed
    if args.markdown is not None:
        if rows:
            print(f"wrote {_write_markdown(args.markdown, head, rows, titles, args.config)}")
        if report is not None:
            print(f"wrote {_write_supervisor_markdown(args.markdown, report, args.config)}")
        if rec is not None:
            print(f"wrote {_write_recognition_markdown(args.markdown, rec, args.config)}")
    if rerun_runs:  # -- rerun: the same logging code as the live view --
        from psn_daemon.view.offline import write_experiments_rrd
        plots += write_experiments_rrd(args.rrd, rerun_runs, cfg)
    for p in plots:
        print(f"wrote {p}")
    # The exit status reports our default tuning (bare, supervised and through the recognition
    # bank) and the supervisor's checks; the paper preset and recognition's own figures (which
    # four sensors cannot all reach) are shown for comparison.
    return 0 if ok_default else 1


def _print_table(head: tuple[str, ...], rows: list[tuple[str, ...]]) -> None:
    widths = [max(len(r[i]) for r in (head, *rows)) for i in range(len(head))]
    line = "  ".join(f"{{:<{w}}}" for w in widths)
    print(line.format(*head))
    print(line.format(*("-" * w for w in widths)))
    for r in rows:
        print(line.format(*r))


SUP_HEAD = ("check", "scenario", "ours", "bound", "result")


Rows = list[tuple[str, ...]]


def _check_row(c: Check) -> tuple[str, ...]:
    return (c.check, c.scenario, _fmt(c.value, c.unit).strip(), f"<= {_fmt(c.bound, c.unit).strip()}",
            "pass" if c.passed else "FAIL")


def _supervisor_rows(report: SupervisorReport) -> tuple[Rows, Rows, Rows]:
    """The supervisor's checks, the enter grid's cases and the 3-sigma counts per run, as rows."""
    checks = [_check_row(c) for c in report.checks]
    cases = [_check_row(c)[1:] for c in report.enter_cases]
    cov = [(name, str(n), f"{100 * a / n:.2f} %" if n else "-", f"{100 * b / n:.2f} %" if n else "-")
           for name, a, b, n in report.coverage]
    return checks, cases, cov


def _supervisor(cfg: PsnConfig | None) -> SupervisorReport:
    from psn_daemon.experiments.supervisor import run_checks

    t0 = time.perf_counter()
    log.info("supervisor checks: running")
    report = run_checks(cfg)
    checks, cases, _ = _supervisor_rows(report)
    print()
    _print_table(("enter case", "latency", "bound", "result"), cases)
    print()
    _print_table(SUP_HEAD, checks)
    print(f"\nsupervisor: {len(checks)} checks over {len(cases)} entering cases and "
          f"{len(report.coverage)} runs with an object in {time.perf_counter() - t0:.1f} s")
    return report


SUPERVISOR_TEXT = (
    "Each check runs `config/scenarios/supervisor_*.yaml` offline (`World.sample` at 1 kHz, "
    "with the scenarios' stuck sensors, ambient steps and occlusions) through the supervisor, "
    "frame by frame, and measures it against its bound (definitions: "
    "`psn_daemon/experiments/supervisor.py`). *leave*: from every sensor's noiseless signal "
    "falling below its presence threshold to LOST or NO_OBJECT. *enter*: with no `filter.x0`, "
    "from the object being both seen and at q2 <= 120 mm to TRACKING with a position error "
    "below 1 mm, on a grid of q1 in {-20, -10, 0, 10, 20} mm, lambda in {0.2, 0.5, 1} and "
    "stopping ranges {60, 90, 120} mm, plus the shipped entering scenarios. *re-acquire*: from "
    "the end of a 0.2 s occlusion of two sensors to TRACKING with error below 1 mm. *no "
    "object*: TRACKING samples without an object (noise, ambient-light steps, stuck sensors). "
    "*3 sigma*: while TRACKING, the share of steps whose error is outside 3 sigma of the "
    "published covariance.")


def _write_supervisor_markdown(path: Path, report: SupervisorReport, config: Path | None) -> Path:
    from psn_daemon.report_markdown import table, write_section

    checks, cases, cov = _supervisor_rows(report)
    used = "each scenario's (config/psn4.yaml)" if config is None else f"`{config}`"
    body = "\n".join([
        f"Config: {used}.", "", SUPERVISOR_TEXT, "", table(SUP_HEAD, checks), "",
        "### Entering cases", "", table(("case", "latency", "bound", "result"), cases), "",
        "### 3 sigma per run", "",
        table(("run", "TRACKING steps", "q1 outside 3 sigma", "q2 outside 3 sigma"), cov,
              align="lrrr")])
    return write_section(path, "supervisor", "The supervisor's checks", body,
                         page_title="The paper's experiments in simulation", intro=MARKDOWN_INTRO)


REC_HEAD = ("check", "layout: scenario", "ours", "bound", "result")


def _recognition_rows(rep: RecognitionReport) -> tuple[Rows, Rows, Rows, Rows]:
    """Recognition's checks, the confusion table, the per-run figures beside the CRLB, and
    the paper's experiments through the bank, as rows."""
    from psn_daemon.experiments.recognition import (
        confusion,
        position_rmse,
        size_error,
        unknown_latency,
    )
    from psn_daemon.messages import ObjectClass

    checks = [_check_row(c) for c in rep.checks]
    conf = []
    for (lay, true), counts in confusion(rep.runs).items():
        tot = sum(counts)
        conf.append((lay, true, *(f"{100 * c / tot:.1f} %" if tot else "-" for c in counts)))
    per = []
    for r in rep.runs:
        unk = r.true_class is ObjectClass.UNKNOWN
        size_unit = "mm" if r.true_class is ObjectClass.CYLINDER else "deg"
        per.append((r.layout, r.name, r.true_class.name,
                    "-" if unk else _fmt(position_rmse(r), "mm").strip(),
                    "-" if unk else _fmt(r.crb[0], "mm").strip(),
                    "-" if unk else _fmt(size_error(r), size_unit).strip(),
                    "-" if unk else _fmt(r.crb[1], size_unit).strip(),
                    _fmt(unknown_latency(r), "s").strip() if unk else "-"))
    paper = [(k, m, p, _fmt(v, u).strip(), f"<= {_fmt(b, u).strip()}", "pass" if ok else "FAIL")
             for k, m, p, v, b, u, ok in rep.paper]
    return checks, conf, per, paper


def _recognition(cfg: PsnConfig | None) -> RecognitionReport:
    from psn_daemon.experiments.recognition import run_checks

    t0 = time.perf_counter()
    log.info("recognition checks: running")
    rep = run_checks(cfg)
    checks, conf, per, paper = _recognition_rows(rep)
    print()
    _print_table(("layout", "true class", "UNKNOWN", "CYLINDER", "PLANE", "CORNER"), conf)
    print()
    _print_table(("layout", "scenario", "class", "position RMSE", "CRLB", "size error",
                  "CRLB", "UNKNOWN after"), per)
    print()
    _print_table(REC_HEAD, checks)
    print()
    _print_table(("sec", "metric", "paper", "ours", "bound", "result"), paper)
    n_fail = sum(1 for c in rep.checks if not c.passed)
    print(f"\nrecognition: {len(rep.runs)} runs, {len(checks)} checks ({n_fail} not reached), "
          f"paper's 4.1-4.3 through the bank {'pass' if rep.paper_passed else 'FAIL'}, in "
          f"{time.perf_counter() - t0:.1f} s")
    return rep


RECOGNITION_TEXT = (
    "Each object scenario (`config/scenarios/object_*.yaml`: cylinders of r = 15, 25, 32.75, "
    "50 and 70 mm, a plate facing the palm and a turning one, and a box edge, a specular "
    "sphere and two cylinders side by side, which no model describes) is sampled offline at "
    "1 kHz (the mismatched truth) and stepped through the recognition bank over the default "
    "candidates (a cylinder of unknown radius and a flat surface), with no `filter.x0`, on the "
    "layouts `psn4` (the scenarios' config, four sensors), `fan8` (eight sensors over 80 mm of "
    "the palm, tilted inwards by up to 20 deg) and, where shipped, `psn8` (config/psn8.yaml: "
    "psn4's palm row and two sensors on each finger). *class*: from 0.5 s after the first TRACKING "
    "(for the unknown objects: after they are first seen), the share of steps whose class is "
    "not the true one. *position*: RMSE of the published position (a cylinder's centre, a "
    "surface's nearest point) over the steps recognised correctly with the object's surface "
    "within 100 mm. *size*: the largest radius (mm) or orientation (deg) error over the last "
    "0.5 s, against 2 mm / 2 deg or 2 sigma of the CRLB where that is wider. *UNKNOWN after*: "
    "from an unknown object's first being seen to the last step it is given a class. CRLB: "
    "one frame's Cramer-Rao sigma (noise only) at the final true state. Definitions: "
    "`psn_daemon/experiments/recognition.py`. The exit status does not include these figures; "
    "it does include the paper's 4.1-4.3 through the bank.")


def _write_recognition_markdown(path: Path, rep: RecognitionReport, config: Path | None) -> Path:
    from psn_daemon.report_markdown import table, write_section

    checks, conf, per, paper = _recognition_rows(rep)
    used = "each scenario's (config/psn4.yaml)" if config is None else f"`{config}`"
    body = "\n".join([
        f"Config: {used}.", "", RECOGNITION_TEXT, "",
        "### Confusion (share of steps by reported class)", "",
        table(("layout", "true class", "UNKNOWN", "CYLINDER", "PLANE", "CORNER"), conf,
              align="llrrrr"), "",
        "### Per run, beside the CRLB", "",
        table(("layout", "scenario", "class", "position RMSE", "CRLB", "size error", "CRLB",
               "UNKNOWN after"), per, align="lllrrrrr"), "",
        "### Checks", "", table(REC_HEAD, checks), "",
        "### The paper's experiments through the bank", "",
        table(("sec", "metric", "paper", "ours", "bound", "result"), paper)])
    return write_section(path, "recognition", "Recognition among object models", body,
                         page_title="The paper's experiments in simulation", intro=MARKDOWN_INTRO)
