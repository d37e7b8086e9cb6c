#!/usr/bin/env python3
"""Benchmark how long commands take to start: the whole process, against ``python -c pass``.

Times, as a user's shell would run them (the venv's ``psn-daemon`` script, output discarded):

- ``python -c pass``: the interpreter alone, the peer every ratio is taken against;
- ``psn-daemon --help`` and ``psn-daemon run --help``: target <= 0.3 s each;
- ``psn-daemon estimate`` on a 10-row signals file of ``config/psn4.yaml``'s sensors (the
  fixed cost of an offline run: imports, config, a filter, the CSV files).

The commands take turns, round after round (each round in a rotated order), so that machine
noise hits them alike; one warm-up round is not counted. Prints per command the median wall
time with its 10th-90th percentile spread, and the median and spread of the per-round ratio
command / ``python -c pass``. The signals and estimates files go to ``out/bench_startup/``.

Every command runs as an installed copy does after its first start, with its bytecode cached:
the cache goes to ``out/bench_startup/pycache`` (``PYTHONPYCACHEPREFIX``, filled by the warm-up
round) whatever ``PYTHONDONTWRITEBYTECODE`` says. ``--no-bytecode-cache`` runs them in the
environment as given instead (with ``PYTHONDONTWRITEBYTECODE`` set, every start then compiles
the project's modules from source).

    .venv/bin/python tools/bench_startup.py [--rounds 30] [--no-bytecode-cache] [--markdown [PATH]]
                                            [--quiet]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from psn_daemon.config import load_config  # noqa: E402
from psn_daemon.model.layouts import synthetic_signals  # noqa: E402
from psn_daemon.progress import set_quiet, track  # noqa: E402
from psn_daemon.report_markdown import BENCHMARKS_PAGE, table, write_benchmark  # noqa: E402

CONFIG = ROOT / "config" / "psn4.yaml"
#: wall-time target of the --help commands, s
HELP_TARGET_S = 0.3
PEER = "python -c pass"


def psn_daemon_command() -> list[str]:
    """The ``psn-daemon`` script next to this interpreter (what a user runs in the venv), or
    ``python -m psn_daemon.cli.main`` where there is none."""
    script = Path(sys.executable).parent / "psn-daemon"
    if script.is_file() and os.access(script, os.X_OK):
        return [str(script)]
    found = shutil.which("psn-daemon")
    return [found] if found else [sys.executable, "-m", "psn_daemon.cli.main"]


def write_signals(path: Path, rows: int = 10) -> Path:
    """A signals CSV (docs/filter.md § Offline estimation) of ``rows`` samples at 1 kHz of the
    Sec. 4.3 motion seen by psn4's sensors, mV."""
    cfg = load_config(CONFIG)
    t, y, _ = synthetic_signals(cfg, rows)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", encoding="utf-8", newline="") as f:
        f.write(",".join(("t", *cfg.sensor_names)) + "\n")
        for ti, yi in zip(t, y, strict=True):
            f.write(",".join((repr(float(ti)), *(repr(float(v)) for v in yi))) + "\n")
    return path


def commands(work: Path) -> dict[str, list[str]]:
    """Label -> argv; the first is the peer."""
    psn = psn_daemon_command()
    signals = write_signals(work / "signals-10.csv")
    return {
        PEER: [sys.executable, "-c", "pass"],
        "psn-daemon --help": [*psn, "--help"],
        "psn-daemon run --help": [*psn, "run", "--help"],
        "psn-daemon estimate (10 rows)": [*psn, "estimate", "--config", str(CONFIG), "--input",
                                          str(signals), "--output", str(work / "estimates-10.csv")],
    }


def command_env(work: Path, bytecode_cache: bool) -> dict[str, str]:
    """The commands' environment: this one, with the bytecode cached under ``work/pycache``
    when ``bytecode_cache``."""
    env = dict(os.environ)
    if bytecode_cache:
        env.pop("PYTHONDONTWRITEBYTECODE", None)
        env["PYTHONPYCACHEPREFIX"] = str(work / "pycache")
    return env


def time_once(argv: list[str], env: dict[str, str] | None = None) -> float:
    """Wall time of one run, s. A failing command stops the benchmark with its stderr."""
    t0 = time.perf_counter()
    r = subprocess.run(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                       stderr=subprocess.PIPE, cwd=ROOT, env=env)
    dt = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed ({r.returncode}): {r.stderr.decode()[-2000:]}")
    return dt


def bench(cmds: dict[str, list[str]], rounds: int, env: dict[str, str] | None = None
          ) -> dict[str, np.ndarray]:
    """Per label, the wall times of ``rounds`` interleaved rounds (after one warm-up), s."""
    labels = list(cmds)
    times: dict[str, list[float]] = {k: [] for k in labels}
    for r in track(range(rounds + 1), desc="startup rounds", unit="round"):
        k = r % len(labels)
        for label in labels[k:] + labels[:k]:  # rotated, so no command always runs first
            dt = time_once(cmds[label], env)
            if r > 0:
                times[label].append(dt)
    return {k: np.array(v) for k, v in times.items()}


def summarise(times: dict[str, np.ndarray]) -> list[tuple[str, float, float, float, float, float,
                                                          float]]:
    """Per label: median, p10, p90 (ms) and the median, p10, p90 of the per-round ratio to the
    peer."""
    peer = times[PEER]
    out = []
    for label, v in times.items():
        ratio = v / peer
        out.append((label, *(float(x) * 1e3 for x in np.percentile(v, [50, 10, 90])),
                    *(float(x) for x in np.percentile(ratio, [50, 10, 90]))))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=30, help="timed rounds (default 30)")
    ap.add_argument("--work", type=Path, default=ROOT / "out" / "bench_startup",
                    help="folder for the signals and estimates files (default out/bench_startup)")
    ap.add_argument("--no-bytecode-cache", dest="bytecode_cache", action="store_false",
                    help="run the commands in this environment as it is (default: with their "
                    "bytecode cached under WORK/pycache, as an installed copy runs)")
    ap.add_argument("--markdown", type=Path, nargs="?", const=BENCHMARKS_PAGE, default=None,
                    metavar="PATH", help="also write the table into this page's bench_startup "
                    "section (default docs/benchmarks.md)")
    ap.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    a = ap.parse_args(argv)
    if a.rounds < 3:
        ap.error("--rounds must be at least 3 (medians and spreads need several rounds)")
    set_quiet(a.quiet)
    cmds = commands(a.work)
    env = command_env(a.work, a.bytecode_cache)
    cache = (f"bytecode cached in {a.work / 'pycache'}" if a.bytecode_cache else
             "environment as given (PYTHONDONTWRITEBYTECODE="
             f"{os.environ.get('PYTHONDONTWRITEBYTECODE', 'unset')})")
    print(f"load average at start: {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs; "
          f"{a.rounds} rounds; psn-daemon is {' '.join(psn_daemon_command())}; {cache}")
    rows = summarise(bench(cmds, a.rounds, env))
    print(f"{'command':<32} {'median ms':>10} {'p10-p90 ms':>15} {'/ python -c pass':>17} "
          f"{'p10-p90':>13} {'target':>16}")
    md_rows = []
    verdicts = []
    for label, med, p10, p90, r50, r10, r90 in rows:
        target = ""
        if label.endswith("--help"):
            ok = p90 / 1e3 <= HELP_TARGET_S   # even the slow starts: the 90th percentile
            target = f"p90 <= {HELP_TARGET_S * 1e3:.0f} ms {'ok' if ok else 'MISSED'}"
            verdicts.append(ok)
        print(f"{label:<32} {med:>10.1f} {p10:>7.1f}-{p90:<7.1f} {r50:>16.2f}x "
              f"{r10:>6.2f}-{r90:<5.2f}x {target:>16}")
        md_rows.append((f"`{label}`", f"{med:.1f}", f"{p10:.1f}-{p90:.1f}", f"{r50:.2f}x",
                        f"{r10:.2f}-{r90:.2f}x", target))
    print(f"load average at end: {os.getloadavg()[0]:.2f}")
    if a.markdown is not None:
        body = "\n".join([
            f"Wall time of the whole process, ms: medians and 10th-90th percentiles over "
            f"{a.rounds} interleaved rounds (one warm-up round dropped); the ratio is the "
            f"command's time over `{PEER}`'s in the same round. Target: each `--help` <= "
            f"{HELP_TARGET_S * 1e3:.0f} ms at the 90th percentile. `estimate` runs on a 10-row "
            "signals file of `config/psn4.yaml`'s sensors. "
            + ("Each command runs with its bytecode cached (as an installed copy does after its "
               "first start; the warm-up round fills the cache)." if a.bytecode_cache else
               "The commands run in the environment as given (`PYTHONDONTWRITEBYTECODE="
               f"{os.environ.get('PYTHONDONTWRITEBYTECODE', 'unset')}`)."), "",
            table(("command", "median ms", "p10-p90 ms", f"/ `{PEER}`", "p10-p90", "target"),
                  md_rows, align="lrrrrl")])
        print(f"wrote {write_benchmark('bench_startup', 'Command start-up', body, a.markdown)}")
    return 0 if all(verdicts) else 1


if __name__ == "__main__":
    sys.exit(main())
