"""Opening the Zenoh session from a :class:`~psn_daemon.config.zenoh.ZenohConfig`.

Defaults keep every byte on the host: a peer that listens on loopback only and does not scout
by multicast, so nothing is sent or accepted beyond 127.0.0.1 unless the config or the command
line names an endpoint. Used by the daemon's sink and by subscribers (``psn-daemon view``).

Two kinds of failure are told apart: a config Zenoh refuses (an unknown ``tls`` or
``access_control`` key, a malformed endpoint) is a :class:`~psn_daemon.errors.ConfigError`
from :func:`zenoh_config`, at start-up; a session that cannot open here (a port taken, an
address not on this host) is a :class:`ZenohOpenError` from :func:`open_session`, which the
daemon logs in one line and runs on without.
"""

from __future__ import annotations

import json
import re
import threading
from typing import Any

import zenoh

from psn_daemon.config.zenoh import ZenohConfig
from psn_daemon.errors import ConfigError, PsnError

#: how long a put waits for room in a full transmit queue before dropping, µs
DROP_WAIT_KEY = "transport/link/tx/queue/congestion_control/drop/wait_before_drop"
#: batches in the transmit queue of data-priority messages (Zenoh's range is 1 to 16)
QUEUE_SIZE_KEY = "transport/link/tx/queue/size/data"
_log_once = threading.Lock()
_log_done = False
#: the part of a Zenoh error worth a log line: up to its first " at /" (a Rust source path)
_SOURCE = re.compile(r"\s+at\s+/\S+")


class ZenohOpenError(PsnError, OSError):
    """The Zenoh session cannot open on this host (port taken, address not local...)."""


def init_logging() -> None:
    """Zenoh's own (Rust) log to stderr at ERROR unless ``RUST_LOG`` says otherwise; once."""
    global _log_done
    with _log_once:
        if not _log_done:
            zenoh.init_log_from_env_or("error")
            _log_done = True


def zenoh_error_text(exc: BaseException) -> str:
    """A Zenoh error in one short line: the message without the Rust source locations."""
    text = str(exc.args[0] if getattr(exc, "args", None) else exc)
    text = _SOURCE.sub("", text).replace("\n", " ").strip()
    return text[:300]


def _insert(cfg: zenoh.Config, key: str, value: Any, what: str) -> None:
    try:
        cfg.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        raise ConfigError(f"Zenoh refuses the value: {zenoh_error_text(exc)}", key=what) from None


def zenoh_config(zc: ZenohConfig) -> zenoh.Config:
    """The Zenoh config of ``zc``: mode, endpoints, scouting, puts that never wait, and the
    ``tls`` and ``access_control`` sections passed through to ``transport/link/tls`` and
    ``access_control``.

    :raises ConfigError: Zenoh refuses a value (an unknown key, a malformed endpoint).
    """
    cfg = zenoh.Config()
    _insert(cfg, "mode", zc.mode, "zenoh.mode")
    _insert(cfg, "listen/endpoints", list(zc.listen), "zenoh.listen")
    _insert(cfg, "connect/endpoints", list(zc.connect), "zenoh.connect")
    _insert(cfg, "scouting/multicast/enabled", zc.multicast_scouting, "zenoh.multicast_scouting")
    # A put that finds the transmit queue full drops at once instead of waiting (Zenoh's
    # default waits up to 1 ms): the 1 kHz loop never waits for an observer. The data queue
    # gets Zenoh's largest size, 16 batches (default 2) of up to 64 KiB: a burst of the loop
    # catching up goes out whole; only a link stalled for seconds drops estimates.
    _insert(cfg, DROP_WAIT_KEY, 0, "zenoh (drop wait)")
    _insert(cfg, QUEUE_SIZE_KEY, 16, "zenoh (queue size)")
    if zc.tls is not None:
        _insert(cfg, "transport/link/tls", dict(zc.tls), "zenoh.tls")
    if zc.access_control is not None:
        _insert(cfg, "access_control", dict(zc.access_control), "zenoh.access_control")
    return cfg


def open_session(zc: ZenohConfig) -> zenoh.Session:
    """Open a session as ``zc`` says.

    :raises ConfigError: see :func:`zenoh_config`.
    :raises ZenohOpenError: Zenoh cannot open it here (say why in one line).
    """
    cfg = zenoh_config(zc)
    init_logging()
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as exc:
        raise ZenohOpenError(zenoh_error_text(exc)) from None
