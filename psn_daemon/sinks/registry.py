"""Lazy registry of sinks: name -> ``"module:factory"``, plus the ``psn.sinks`` entry points.

A factory is ``factory(cfg, args) -> Sink | None``: ``cfg`` is the loaded
:class:`~psn_daemon.config.types.PsnConfig`, ``args`` the ``psn-daemon run`` argparse namespace
(or None, e.g. from replay). Returning None means "not enabled by this config/arguments", so
every registered sink is offered the chance to start and the loop never names one. Modules are
imported only when the daemon builds its sinks, as python-can's interface table does.

Third-party sinks plug in without touching this file through an entry point::

    [project.entry-points."psn.sinks"]
    mysink = "mypkg.mysink:create"
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING, Any

from psn_daemon.errors import ConfigError

if TYPE_CHECKING:  # the sinks need numpy; `psn-daemon run --help` imports this module
    from psn_daemon.sinks.base import Sink

log = logging.getLogger(__name__)

SinkFactory = Callable[[Any, Any], "Sink | None"]

#: name -> "module:factory". Each sink's owner adds its line.
SINKS: dict[str, str] = {
    "udp_stream": "psn_daemon.sinks.udp_stream:create",
    "recorder": "psn_daemon.sinks.recorder:create",
    "zenoh": "psn_daemon.sinks.zenoh_sink:create",
}

#: name -> "module:function" adding a sink's own options to ``psn-daemon run``'s parser
#: (``function(parser)``); point it at a light module, since every CLI start imports it.
SINK_ARGUMENTS: dict[str, str] = {
    "udp_stream": "psn_daemon.config.stream:add_run_arguments",
    "recorder": "psn_daemon.config.record:add_run_arguments",
    "rerun": "psn_daemon.config.rerun:add_rerun_arguments",
    "zenoh": "psn_daemon.config.zenoh:add_run_arguments",
}

ENTRY_POINT_GROUP = "psn.sinks"


def available() -> dict[str, str]:
    """Every known sink: the built-in table merged with the ``psn.sinks`` entry points."""
    from importlib.metadata import entry_points  # slow to import; only needed here

    out = dict(SINKS)
    try:
        for ep in entry_points(group=ENTRY_POINT_GROUP):
            out.setdefault(ep.name, ep.value)
    except Exception as exc:  # broken third-party metadata must not stop the daemon
        log.warning("cannot read %s entry points: %s", ENTRY_POINT_GROUP, exc)
    return out


def load_factory(name: str, target: str) -> SinkFactory:
    """Import ``"module:factory"``.

    :raises ConfigError: when the module or the attribute does not exist.
    """
    mod_name, _, attr = target.partition(":")
    try:
        mod = importlib.import_module(mod_name)
        return getattr(mod, attr)  # type: ignore[no-any-return]
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"sink {name!r}: cannot load {target!r}: {exc}") from exc


def add_sink_arguments(parser: Any) -> None:
    """Let each sink in :data:`SINK_ARGUMENTS` add its options to the ``run`` parser."""
    for name, target in SINK_ARGUMENTS.items():
        load_factory(name, target)(parser)  # type: ignore[call-arg]


def build_sinks(cfg: Any, args: Any = None, names: Iterable[str] | None = None) -> list[Sink]:
    """Construct the enabled sinks, in registry order.

    :param names: restrict to these sink names (default: all registered).
    :raises ConfigError: from a factory that rejects its config, or an unknown name. Sinks
        already built are closed first, so nothing is left half-open.
    """
    table = available()
    wanted = list(table) if names is None else list(names)
    unknown = [n for n in wanted if n not in table]
    if unknown:
        raise ConfigError(f"unknown sink(s) {', '.join(unknown)}; known: {', '.join(table)}")
    sinks: list[Sink] = []
    try:
        for name in wanted:
            sink = load_factory(name, table[name])(cfg, args)
            if sink is not None:
                log.info("sink %s enabled", name)
                sinks.append(sink)
    except BaseException:
        close_sinks(sinks)
        raise
    for i, sink in enumerate(sinks):
        # A sink that forwards the controller datagram reuses the stream sink's bytes (packed
        # once per estimate); it runs after it, in registry order.
        if hasattr(sink, "wire_source"):
            sink.wire_source = next((s for s in sinks[:i] if hasattr(s, "wire_of")), None)
    return sinks


def close_sinks(sinks: Iterable[Sink]) -> None:
    """Close every sink, logging (not raising) failures so that one broken sink cannot keep the
    others from flushing."""
    for s in sinks:
        try:
            s.close()
        except Exception:
            log.exception("sink %s failed to close", getattr(s, "name", type(s).__name__))
