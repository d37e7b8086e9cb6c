"""``psn-daemon`` entry point: dispatches to one module per sub-command.

Each command module defines ``HELP: str``, ``add_arguments(parser)`` and ``run(args) -> int``.
A command module imports only what its options need (argparse and light modules: no numpy,
scipy, yaml or rerun) and its implementation inside ``run``. ``psn-daemon CMD ...`` imports the
module of CMD alone (the other commands are only named), ``psn-daemon --help`` every module for
its ``HELP``, so both start at once; ``tests/test_cli_startup.py`` checks what ``--help``
imports.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.util
import logging
import sys
from collections.abc import Collection, Sequence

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
    "view": "psn_daemon.cli.view",
}

_QUIET_HELP = "no progress bars (they are drawn only when stdout and stderr are terminals)"


def version() -> str:
    """The installed distribution's version, or the package's own when it is not installed."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        return dist_version("psn-daemon")
    except PackageNotFoundError:
        from psn_daemon import __version__
        return __version__


class _VersionAction(argparse.Action):
    """``--version``: print it and exit; the version is looked up only when asked for."""

    def __init__(self, option_strings: Sequence[str], dest: str = argparse.SUPPRESS,
                 default: str = argparse.SUPPRESS, help: str | None = None) -> None:
        super().__init__(option_strings=option_strings, dest=dest, default=default, nargs=0,
                         help=help)

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: object, option_string: str | None = None) -> None:
        print(f"{parser.prog} {version()}")
        parser.exit()


def build_parser(options_of: Collection[str] | None = None) -> argparse.ArgumentParser:
    """The ``psn-daemon`` parser. ``options_of``: the commands whose options are added; None:
    every command's. With one or more known commands there, the other commands' modules are not
    imported (they are offered by name, without their help); with none (``()``), every module
    is imported for its help and no command's options are added."""
    known = [] if options_of is None else [c for c in options_of if c in COMMANDS]
    parser = argparse.ArgumentParser(prog="psn-daemon", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action=_VersionAction, help="print the version and exit")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more log output (-v info, -vv debug)")
    parser.add_argument("-q", "--quiet", action="store_true", default=False, help=_QUIET_HELP)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, mod_name in COMMANDS.items():
        if known and name not in known:
            # Named only, for the choices of an error message; what it would run is unknown.
            if importlib.util.find_spec(mod_name) is not None:
                sub.add_parser(name)
            continue
        try:
            mod = importlib.import_module(mod_name)
        except ModuleNotFoundError as exc:
            if exc.name == mod_name:
                continue
            raise
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        if options_of is None or name in options_of:
            mod.add_arguments(p)
        # Also after the command; SUPPRESS keeps the subparser from resetting a global -q.
        with contextlib.suppress(argparse.ArgumentError):  # the command has its own --quiet
            p.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
                           help=_QUIET_HELP)
        p.set_defaults(_run=mod.run)
    return parser


def _command_of(argv: Sequence[str]) -> str | None:
    """The command named in ``argv``: its first word that is not an option (the options before
    the command take no value); None when there is none, or ``-h``/``--help`` comes before it
    (the help that then prints lists every command)."""
    for a in argv:
        if a in ("-h", "--help"):
            return None
        if not a.startswith("-"):
            return a
    return None


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    # Only the chosen command's module and options: `psn-daemon CMD` waits for no other
    # command's imports, and `psn-daemon --help` for no command's options.
    command = _command_of(argv)
    parser = build_parser(options_of=() if command is None else (command,))
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from psn_daemon.progress import set_quiet
    set_quiet(args.quiet)
    try:
        return int(args._run(args) or 0)
    except PsnError as exc:
        print(f"psn-daemon {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
