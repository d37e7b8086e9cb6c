"""``psn-daemon status [--socket PATH]``: ask a running daemon for its status and print it.

Reads the daemon's Unix status socket (see :mod:`psn_daemon.daemon.status_server`) and prints
every field, or the raw JSON with ``--json``. Exit codes follow the health: 0 OK, 1 WARN,
2 ERROR, 3 STALE, 4 no daemon answering. Imports nothing heavy (no numpy).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
from typing import Any, TextIO

from psn_daemon.daemon.socket_paths import candidate_socket_paths

log = logging.getLogger(__name__)

HELP = ("print the status of a running daemon (health, track state, counters, loop timing, "
        "last estimate)")

_EXIT = {"OK": 0, "WARN": 1, "ERROR": 2, "STALE": 3}
EXIT_NO_DAEMON = 4


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--socket", default=None,
                   help="the daemon's status socket (default: the first that exists of "
                        f"{', '.join(candidate_socket_paths())})")
    p.add_argument("--json", action="store_true", help="print the raw JSON document")


def run(args: argparse.Namespace) -> int:
    from psn_daemon.daemon.status_server import query

    path = args.socket or _find_socket(candidate_socket_paths())
    try:
        doc = query(path)
    except (OSError, ValueError) as exc:
        print(f"psn-daemon status: no daemon answering at {path} ({exc})", file=sys.stderr)
        return EXIT_NO_DAEMON
    if args.json:
        json.dump(doc, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print_status(doc, sys.stdout)
    return _EXIT.get(str(doc.get("health")), 2)


def _find_socket(paths: list[str]) -> str:
    """The first of ``paths`` that exists, else the first (for the error message)."""
    return next((p for p in paths if os.path.exists(p)), paths[0])


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.6g}"
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return str(v)


def print_status(doc: dict[str, Any], out: TextIO) -> None:
    """Human-readable rendering of every field of the status document."""
    reasons = doc.get("reasons") or []
    out.write(f"health   {doc.get('health')}" + (f"  ({'; '.join(reasons)})" if reasons else "") + "\n")
    for key in ("link", "port", "config", "pid", "uptime_s", "rate_hz", "connects",
                "disconnects", "handshakes", "reloads", "handshake_error", "sinks"):
        if key in doc:
            out.write(f"{key:<16} {_fmt(doc[key])}\n")
    for section in ("track", "rates", "loop_us", "board", "board_status", "estimate", "counters",
                    "decoder"):
        val = doc.get(section)
        if val is None:
            out.write(f"{section}: none\n")
            continue
        out.write(f"{section}:\n")
        for k, v in val.items():
            out.write(f"  {k:<22} {_fmt(v)}\n")
    extra = set(doc) - {"health", "reasons", "link", "port", "config", "pid", "uptime_s",
                        "rate_hz", "connects", "disconnects", "handshakes", "reloads",
                        "handshake_error", "sinks", "rates", "loop_us", "board", "board_status",
                        "estimate", "counters", "decoder", "version", "track"}
    for k in sorted(extra):
        out.write(f"{k:<16} {_fmt(doc[k])}\n")
