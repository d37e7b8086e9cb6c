"""The ``rerun:`` config section: the rerun view of the daemon (``psn-daemon view``, which
``psn-daemon run`` starts as its child when an output is asked for; docs/live-view.md).

YAML (every key optional; an absent section leaves rerun off unless the command line asks)::

    rerun:
      rrd: runs/psn.rrd             # record everything to this .rrd file
      serve: true                   # host a gRPC server a viewer can attach to at any time
      port: 9876                    # gRPC port (0: pick a free one and print it)
      bind: 127.0.0.1               # loopback by default; 0.0.0.0 serves every interface
      server_memory_limit: 64MB     # history buffered for late viewers ("64MB", "1GiB", "10%")
      spawn_viewer: false           # start a native viewer attached to the server (needs a display)
      web_viewer_port: null         # also serve the web viewer over HTTP on this port
      batch_period_ms: 50           # the view writes what arrived every this many ms (20-50 is sane)
      geometry_rate_hz: 30          # how often the gripper view is redrawn (board time)
      trail_s: 1.5                  # length of the fading trail of past estimates, s
      plot_window_s: 10             # time window the plots show, s before the time cursor
      los_length: 160               # drawn length of each line of sight, mm

The per-sensor plots (counts, gain, signal vs h(x̂), innovation) show the detail the daemon
publishes, at ``zenoh.detail_rate_hz`` (:mod:`psn_daemon.config.zenoh`); offline (replay) the
same rate applies. The command line (``psn-daemon run`` or ``psn-daemon view`` with
``--rrd/--rerun-serve/--rerun-bind/--spawn-viewer/--web-viewer``) overrides these; see
:func:`add_rerun_arguments`.
"""

from __future__ import annotations

import argparse
import ipaddress
import logging
import re
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the YAML loader; `psn-daemon run --help` imports this module for its options
    from psn_daemon.config.validate import Node

log = logging.getLogger(__name__)

DEFAULT_GRPC_PORT = 9876
DEFAULT_WEB_PORT = 9090
DEFAULT_BIND = "127.0.0.1"
DEFAULT_MEMORY_LIMIT = "64MB"

_MEMORY_RE = re.compile(r"^\s*(\d+(\.\d+)?)\s*(B|kB|KB|KiB|MB|MiB|GB|GiB|TB|TiB|%)\s*$")

_KEYS = ("rrd", "serve", "port", "bind", "server_memory_limit", "spawn_viewer", "web_viewer_port",
         "batch_period_ms", "geometry_rate_hz", "trail_s", "plot_window_s", "los_length")


@dataclass(frozen=True)
class RerunConfig:
    """Settings of the rerun view. Times in s unless the name says otherwise, lengths in mm.

    :param rrd: path of the .rrd file to record to, or None.
    :param serve: host a gRPC server (``rerun+http://bind:port/proxy``) for viewers.
    :param port: its TCP port; 0 picks a free port at start-up.
    :param bind: the IP address it listens on (loopback unless set otherwise).
    :param server_memory_limit: size of the server's history buffer (oldest data dropped first).
    :param spawn_viewer: start a native viewer process attached to the server.
    :param web_viewer_port: serve the web viewer on this HTTP port (None: don't).
    :param batch_period_ms: the view's batching period, ms.
    :param geometry_rate_hz: redraw rate of the gripper view, Hz of board time.
    :param trail_s: length of the trail of past estimates in the gripper view, s.
    :param plot_window_s: visible window of the time-series plots, s.
    :param los_length: drawn length of each sensor's line of sight, mm.
    """

    rrd: str | None = None
    serve: bool = False
    port: int = DEFAULT_GRPC_PORT
    bind: str = DEFAULT_BIND
    server_memory_limit: str = DEFAULT_MEMORY_LIMIT
    spawn_viewer: bool = False
    web_viewer_port: int | None = None
    batch_period_ms: float = 50.0
    geometry_rate_hz: float = 30.0
    trail_s: float = 1.5
    plot_window_s: float = 10.0
    los_length: float = 160.0

    @property
    def active(self) -> bool:
        """True when there is anywhere to send data (a file, a server or a viewer)."""
        return bool(self.rrd) or self.serve or self.spawn_viewer or self.web_viewer_port is not None

    @property
    def needs_server(self) -> bool:
        """Spawned and web viewers attach to the gRPC server, so either one implies it."""
        return self.serve or self.spawn_viewer or self.web_viewer_port is not None


def check_memory_limit(text: str) -> str:
    """Validate a rerun memory limit such as ``64MB``, ``1GiB`` or ``25%``; raises ValueError."""
    m = _MEMORY_RE.match(text)
    if not m:
        raise ValueError(f"expected a size such as 64MB, 1GiB or 25%, got {text!r}")
    if m.group(3) == "%" and not 0 < float(m.group(1)) <= 100:
        raise ValueError(f"expected a percentage between 0 and 100, got {text!r}")
    return text.strip()


def check_bind(text: str) -> str:
    """Validate an IP literal to bind to; raises ValueError (host names are not accepted)."""
    try:
        return str(ipaddress.ip_address(text.strip()))
    except ValueError:
        raise ValueError(f"expected an IP address such as 127.0.0.1 or 0.0.0.0, got {text!r}") from None


def check_port(port: int, *, allow_zero: bool = True) -> int:
    """Validate a TCP port number; raises ValueError."""
    lo = 0 if allow_zero else 1
    if not lo <= port <= 65535:
        raise ValueError(f"expected a port between {lo} and 65535, got {port}")
    return port


def parse_rerun(node: Node) -> RerunConfig:
    """Parse the ``rerun:`` section (an absent or null section gives the defaults: rerun off)."""
    if node.value is None:
        return RerunConfig()
    f = node.mapping(optional=_KEYS)
    d = RerunConfig()
    kw: dict[str, object] = {}
    if (n := f.opt("rrd")) is not None:
        kw["rrd"] = n.as_str()
    for key in ("serve", "spawn_viewer"):
        if key in f:
            kw[key] = f.get(key).as_bool()
    for key in ("port", "web_viewer_port"):
        if (n := f.opt(key)) is not None:
            kw[key] = n.as_int(lo=0 if key == "port" else 1, hi=65535)
    if (n := f.opt("bind")) is not None:
        try:
            kw["bind"] = check_bind(n.as_str())
        except ValueError as exc:
            raise n.error(str(exc)) from None
    if (n := f.opt("server_memory_limit")) is not None:
        try:
            kw["server_memory_limit"] = check_memory_limit(str(n.value))
        except ValueError as exc:
            raise n.error(str(exc)) from None
    if (n := f.opt("batch_period_ms")) is not None:
        kw["batch_period_ms"] = n.as_float(lo=1.0, hi=1000.0, unit="ms")
    if (n := f.opt("geometry_rate_hz")) is not None:
        kw["geometry_rate_hz"] = n.as_float(lo=0.1, hi=1000.0, unit="Hz")
    if (n := f.opt("trail_s")) is not None:
        kw["trail_s"] = n.as_float(lo=0.0, hi=60.0, unit="s")
    if (n := f.opt("plot_window_s")) is not None:
        kw["plot_window_s"] = n.as_float(lo=0.1, lo_open=False, hi=3600.0, unit="s")
    if (n := f.opt("los_length")) is not None:
        kw["los_length"] = n.as_float(lo=1.0, hi=2000.0, unit="mm")
    cfg = RerunConfig(**{**d.__dict__, **kw})  # type: ignore[arg-type]
    if cfg.web_viewer_port is not None and cfg.web_viewer_port == cfg.port:
        raise f.get("web_viewer_port").error(f"the web viewer and the gRPC server both use port {cfg.port}")
    return cfg


def add_rerun_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the rerun overrides to a sub-command's parser (``psn-daemon run``, ``view``)."""
    g = parser.add_argument_group("rerun viewer (overrides the config's rerun: section)")
    g.add_argument("--rrd", metavar="PATH", help="record the rerun view to this .rrd file")
    g.add_argument("--rerun-serve", metavar="PORT", nargs="?", type=int, const=-1, default=None,
                   help="serve gRPC for a rerun viewer to attach to (default port from the config, "
                        "else 9876; 0 picks a free port)")
    g.add_argument("--rerun-bind", metavar="IP", default=None,
                   help="address the rerun server listens on (default 127.0.0.1; 0.0.0.0 for all)")
    g.add_argument("--rerun-memory-limit", metavar="SIZE", default=None,
                   help="history the server keeps for late viewers, e.g. 64MB, 1GiB, 10%%")
    g.add_argument("--spawn-viewer", action="store_true", default=None,
                   help="start a native rerun viewer attached to the server (needs a display)")
    g.add_argument("--web-viewer", metavar="PORT", type=int, default=None,
                   help="also serve rerun's web viewer on this HTTP port")


def add_rrd_argument(parser: argparse.ArgumentParser) -> None:
    """Only ``--rrd PATH``, for offline commands (replay, experiments)."""
    parser.add_argument("--rrd", metavar="PATH", help="write the run to this rerun .rrd file")


def settings_from(base: RerunConfig | None, args: argparse.Namespace | None) -> RerunConfig:
    """The config's ``rerun:`` section with the command line's overrides applied.

    Raises ValueError (with what was expected) for a bad IP, port or memory limit.
    """
    s = base or RerunConfig()
    if args is None:
        return s
    kw: dict[str, Any] = {}
    if getattr(args, "rrd", None):
        kw["rrd"] = str(args.rrd)
    serve = getattr(args, "rerun_serve", None)
    if serve is not None:
        kw["serve"] = True
        if serve >= 0:
            kw["port"] = check_port(serve)
    if getattr(args, "rerun_bind", None):
        kw["bind"] = check_bind(args.rerun_bind)
    if getattr(args, "rerun_memory_limit", None):
        kw["server_memory_limit"] = check_memory_limit(args.rerun_memory_limit)
    if getattr(args, "spawn_viewer", None):
        kw["spawn_viewer"] = True
    if getattr(args, "web_viewer", None) is not None:
        kw["web_viewer_port"] = check_port(args.web_viewer, allow_zero=False)
    return replace(s, **kw)
