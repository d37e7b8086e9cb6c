"""The ``zenoh:`` config section: the observers' publish path (docs/observers.md).

YAML::

    zenoh:
      enabled: true                     # default true
      device: left                      # psn/<device>/...; default: this host's name
      mode: peer                        # peer (default) or client (through a router)
      listen: [tcp/127.0.0.1:7447]      # default: loopback only, Zenoh's port
      connect: [tcp/10.0.0.2:7447]      # default none
      multicast_scouting: false         # default false: nothing leaves the host unasked
      detail_rate_hz: 200               # per-sensor detail, Hz of board time (+ notable steps)
      tls: {...}                        # Zenoh's transport/link/tls section, passed through
      access_control: {...}             # Zenoh's access_control section, passed through

The shape of every key is checked here; whether Zenoh accepts the ``tls`` and
``access_control`` keys is checked when the session's config is built
(:func:`psn_daemon.publish.session.zenoh_config`), still at start-up. This module stays light
(no Zenoh, no numpy): ``psn-daemon run --help`` imports it for :func:`add_run_arguments`.
"""

from __future__ import annotations

import re
import socket
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

from psn_daemon.errors import ConfigError

if TYPE_CHECKING:  # the validator needs yaml; `psn-daemon run --help` imports this module
    from psn_daemon.config.validate import Node

#: Zenoh's own default port.
DEFAULT_ZENOH_PORT = 7447
DEFAULT_LISTEN = (f"tcp/127.0.0.1:{DEFAULT_ZENOH_PORT}",)
DEFAULT_DETAIL_RATE_HZ = 200.0
MODES = ("peer", "client")
#: ``<protocol>/<address>`` with an optional ``?metadata`` and ``#config`` (Zenoh's form)
_ENDPOINT = re.compile(r"^([a-z][a-z0-9-]*)/([^?#\s]+)(\?[^#\s]*)?(#\S*)?$")
#: protocols whose address is ``host:port``
_HOST_PORT = ("tcp", "udp", "tls", "quic", "ws")
_DEVICE = re.compile(r"[A-Za-z0-9_.-]{1,64}")


def default_device() -> str:
    """This host's name up to its first dot, as a device name (``psn`` if it is not one)."""
    name = socket.gethostname().split(".")[0]
    return name if _DEVICE.fullmatch(name) else "psn"


@dataclass(frozen=True)
class ZenohConfig:
    """The Zenoh session and what is published on it.

    :param enabled: publish at all.
    :param device: the device name, the ``<device>`` of every key (docs/observers.md).
    :param mode: Zenoh's mode: ``peer`` or ``client``.
    :param listen: endpoints to accept sessions on (``tcp/127.0.0.1:7447``).
    :param connect: endpoints to connect to (a router, another peer).
    :param multicast_scouting: let Zenoh discover peers by UDP multicast.
    :param detail_rate_hz: rate of the per-sensor detail, Hz of board time (every notable step
        is published too); None: every step.
    :param tls: Zenoh's ``transport/link/tls`` section, as given (None: Zenoh's defaults).
    :param access_control: Zenoh's ``access_control`` section, as given (None: none).
    """

    enabled: bool = True
    device: str = field(default_factory=default_device)
    mode: str = "peer"
    listen: tuple[str, ...] = DEFAULT_LISTEN
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    detail_rate_hz: float | None = DEFAULT_DETAIL_RATE_HZ
    tls: Mapping[str, Any] | None = None
    access_control: Mapping[str, Any] | None = None


def check_endpoint(text: str) -> str:
    """``text`` if it is a Zenoh endpoint (``tcp/127.0.0.1:7447``, ``tcp/[::1]:7447``,
    ``tls/host:7447``, ``unixsock-stream//tmp/psn.sock``...); else ValueError saying the form."""
    m = _ENDPOINT.match(text) if isinstance(text, str) else None
    if m is None:
        raise ValueError(f"expected a Zenoh endpoint <protocol>/<address> such as "
                         f"tcp/127.0.0.1:{DEFAULT_ZENOH_PORT}, got {text!r}")
    proto, addr = m.group(1), m.group(2)
    if proto in _HOST_PORT:
        host, sep, port = addr.rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise ValueError(f"expected {proto}/<host>:<port> with a port from 0 to 65535, "
                             f"got {text!r}")
        if ":" in host and not (host.startswith("[") and host.endswith("]")):
            raise ValueError(f"IPv6 addresses go in brackets, as {proto}/[{host}]:{port}; "
                             f"got {text!r}")
    return text


def _endpoints(node: Node) -> tuple[str, ...]:
    out: list[str] = []
    for it in node.sequence():
        try:
            out.append(check_endpoint(it.value))
        except ValueError as exc:
            raise it.error(str(exc)) from None
    if len(set(out)) != len(out):
        raise node.error("duplicate endpoint")
    return tuple(out)


def _section(node: Node) -> dict[str, Any]:
    """A passed-through Zenoh section: a mapping of plain YAML values."""
    if not isinstance(node.value, Mapping):
        raise node.error("expected a mapping (Zenoh's own keys, see docs/observers.md)")
    return dict(node.value)


def parse_zenoh(node: Node) -> ZenohConfig:
    """Parse the ``zenoh:`` section (an absent or empty one gives the defaults)."""
    if node.value is None:
        return ZenohConfig()
    f = node.mapping(optional=("enabled", "device", "mode", "listen", "connect",
                               "multicast_scouting", "detail_rate_hz", "tls", "access_control"))
    kw: dict[str, Any] = {}
    if (n := f.opt("enabled")) is not None:
        kw["enabled"] = n.as_bool()
    if (n := f.opt("device")) is not None:
        name = n.as_str()
        if not _DEVICE.fullmatch(name):
            raise n.error(f"device name {name!r}: use 1 to 64 letters, digits, '_', '.' or '-' "
                          "(it becomes a part of the Zenoh key psn/<device>/...)")
        kw["device"] = name
    if (n := f.opt("mode")) is not None:
        kw["mode"] = n.as_str(choices=MODES)
    if "listen" in f:
        n = f.get("listen")
        kw["listen"] = () if n.value is None else _endpoints(n)
    if (n := f.opt("connect")) is not None:
        kw["connect"] = _endpoints(n)
    if (n := f.opt("multicast_scouting")) is not None:
        kw["multicast_scouting"] = n.as_bool()
    if "detail_rate_hz" in f:
        n = f.get("detail_rate_hz")
        kw["detail_rate_hz"] = None if n.value is None else n.as_float(lo=0.0, lo_open=True,
                                                                          unit="Hz")
    if (n := f.opt("tls")) is not None:
        kw["tls"] = _section(n)
    if (n := f.opt("access_control")) is not None:
        kw["access_control"] = _section(n)
    zc = ZenohConfig(**kw)
    if zc.mode == "client" and not zc.connect and zc.enabled:
        raise node.error("mode client needs a connect endpoint (a Zenoh router)")
    return zc


def with_arguments(zc: ZenohConfig, args: Any) -> ZenohConfig:
    """``zc`` with ``psn-daemon run``'s options applied: ``--zenoh-listen`` and
    ``--zenoh-connect`` replace the config's lists, ``--zenoh-device`` its device,
    ``--no-zenoh`` turns it off.

    :raises ConfigError: an option's endpoint or device name is malformed.
    """
    kw: dict[str, Any] = {}
    for opt in ("listen", "connect"):
        given: Sequence[str] | None = getattr(args, f"zenoh_{opt}", None)
        if given:
            try:
                kw[opt] = tuple(check_endpoint(e) for e in given)
            except ValueError as exc:
                raise ConfigError(str(exc), key=f"--zenoh-{opt}") from None
    dev = getattr(args, "zenoh_device", None)
    if dev is not None:
        if not _DEVICE.fullmatch(dev):
            raise ConfigError(f"device name {dev!r}: use 1 to 64 letters, digits, '_', '.' or '-'",
                              key="--zenoh-device")
        kw["device"] = dev
    if getattr(args, "no_zenoh", False):
        kw["enabled"] = False
    return replace(zc, **kw) if kw else zc


def add_run_arguments(parser: Any) -> None:
    """``psn-daemon run``'s Zenoh options (registered in ``sinks.registry.SINK_ARGUMENTS``)."""
    parser.add_argument("--zenoh-listen", action="append", metavar="ENDPOINT",
                        help="accept observers' Zenoh sessions on ENDPOINT (repeatable; replaces "
                             f"zenoh.listen; default tcp/127.0.0.1:{DEFAULT_ZENOH_PORT})")
    parser.add_argument("--zenoh-connect", action="append", metavar="ENDPOINT",
                        help="connect the Zenoh session to ENDPOINT, e.g. a router "
                             "(repeatable; replaces zenoh.connect)")
    parser.add_argument("--zenoh-device", metavar="NAME",
                        help="device name of the published keys psn/NAME/... (zenoh.device)")
    parser.add_argument("--no-zenoh", action="store_true",
                        help="do not publish for observers on Zenoh")
