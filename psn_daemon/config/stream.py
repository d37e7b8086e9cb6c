"""The ``stream:`` config section: where the controller stream sends its UDP datagrams.

YAML::

    stream:
      enabled: true                 # default true
      destinations:                 # default ["127.0.0.1:47600"]
        - 127.0.0.1:47600
        - "[::1]:47601"             # IPv6 literals go in brackets
        - controller.local:47600    # names are resolved once, when the daemon starts
        - 47602                     # a bare port means 127.0.0.1:<port>

The datagram format is documented in docs/controller-stream.md.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the YAML loader; `psn-daemon run --help` imports this module for its options
    from psn_daemon.config.validate import Node

log = logging.getLogger(__name__)

#: UDP port the stream goes to (and :class:`psn_daemon.client.EstimateClient` listens on) by default.
DEFAULT_STREAM_PORT = 47600
DEFAULT_STREAM_HOST = "127.0.0.1"


@dataclass(frozen=True)
class Destination:
    """One UDP destination: ``host`` is a name or an address literal (no brackets)."""

    host: str
    port: int

    def __str__(self) -> str:
        return f"[{self.host}]:{self.port}" if ":" in self.host else f"{self.host}:{self.port}"


@dataclass(frozen=True)
class StreamConfig:
    """The controller stream. ``destinations`` is never empty when ``enabled``."""

    enabled: bool = True
    destinations: tuple[Destination, ...] = (Destination(DEFAULT_STREAM_HOST, DEFAULT_STREAM_PORT),)


def parse_destination(text: str) -> Destination:
    """Parse ``host:port`` or ``[v6addr]:port``; raises ValueError with what was expected."""
    s = text.strip()
    if s.startswith("["):
        host, sep, rest = s[1:].partition("]")
        if not sep or not rest.startswith(":"):
            raise ValueError(f"expected [address]:port, got {text!r}")
        port_s = rest[1:]
    else:
        host, sep, port_s = s.rpartition(":")
        if not sep:
            raise ValueError(f"expected host:port, got {text!r}")
        if ":" in host:
            raise ValueError(f"IPv6 addresses go in brackets, as [{host}]:{port_s}; got {text!r}")
    if not host:
        raise ValueError(f"missing host in {text!r}")
    if not port_s.isdigit():
        raise ValueError(f"expected a port number after ':', got {port_s!r} in {text!r}")
    port = int(port_s)
    if not 1 <= port <= 65535:
        raise ValueError(f"expected a port between 1 and 65535, got {port} in {text!r}")
    return Destination(host, port)


def parse_stream(node: Node) -> StreamConfig:
    """Parse the ``stream:`` section (an absent section gives the defaults)."""
    if node.value is None:
        return StreamConfig()
    f = node.mapping(optional=("enabled", "destinations"))
    enabled = f.get("enabled").as_bool() if "enabled" in f else True
    dests = StreamConfig().destinations
    if (dn := f.opt("destinations")) is not None:
        items = dn.sequence(min_len=1 if enabled else 0)
        parsed: list[Destination] = []
        for it in items:
            v = it.value
            if isinstance(v, int) and not isinstance(v, bool):
                v = f"{DEFAULT_STREAM_HOST}:{v}"  # a bare port number means loopback
            elif not isinstance(v, str) or not v:
                raise it.error(f"expected host:port, got {v!r}")
            try:
                parsed.append(parse_destination(v))
            except ValueError as exc:
                raise it.error(str(exc)) from None
        if len(set(parsed)) != len(parsed):
            raise dn.error("duplicate destination")
        dests = tuple(parsed)
    return StreamConfig(enabled=enabled, destinations=dests)


def add_run_arguments(parser: Any) -> None:
    """``psn-daemon run --no-stream`` (registered in ``sinks.registry.SINK_ARGUMENTS``)."""
    parser.add_argument("--no-stream", action="store_true",
                        help="do not send estimates to the stream destinations")
