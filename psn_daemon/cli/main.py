"""``psn-daemon`` entry point: dispatches to one module per sub-command.

Each command module defines ``HELP: str``, ``add_arguments(parser)`` and ``run(args) -> int``.
Modules are imported lazily so that ``psn-daemon status`` does not pay for numpy, rerun, etc.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from psn_daemon.errors import PsnError

#: command name -> module path. A command whose module is absent is not offered.
COMMANDS: dict[str, str] = {
    "estimate": "psn_daemon.cli.estimate",
    "experiments": "psn_daemon.cli.experiments",
    "sim": "psn_daemon.cli.sim",
    "run": "psn_daemon.cli.run",
    "replay": "psn_daemon.cli.replay",
    "status": "psn_daemon.cli.status",
    "calibrate": "psn_daemon.cli.calibrate",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="psn-daemon", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more log output (-v info, -vv debug)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, mod_name in COMMANDS.items():
        try:
            mod = importlib.import_module(mod_name)
        except ModuleNotFoundError as exc:
            if exc.name == mod_name:
                continue
            raise
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args._run(args) or 0)
    except PsnError as exc:
        print(f"psn-daemon {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
