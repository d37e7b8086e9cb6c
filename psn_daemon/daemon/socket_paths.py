"""Where the status socket lives: the paths the daemon serves at and ``psn-daemon status`` tries.

Only ``os`` and ``pathlib``, so that ``psn-daemon run --help`` and ``psn-daemon status --help``
can show these defaults without importing the status server
(:mod:`psn_daemon.daemon.status_server`, which re-exports them).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

#: the directory of the system daemon's socket (the systemd unit's ``RuntimeDirectory=``)
SYSTEM_RUNTIME_DIR = "/run/psn-daemon"
#: socket file name inside a runtime directory
SOCKET_NAME = "status.sock"


def default_socket_path(env: Mapping[str, str] | None = None) -> str:
    """Where the daemon serves its status and ``psn-daemon status`` looks first.

    ``$PSN_STATUS_SOCKET``, else ``$RUNTIME_DIRECTORY/status.sock`` (systemd's
    ``RuntimeDirectory=``; its first entry), else ``$XDG_RUNTIME_DIR/psn-daemon.sock`` (a
    user's private runtime directory), else ``/run/psn-daemon/status.sock``
    (:data:`SYSTEM_RUNTIME_DIR`, the shipped unit's runtime directory).
    """
    env = os.environ if env is None else env
    if p := env.get("PSN_STATUS_SOCKET"):
        return p
    if p := env.get("RUNTIME_DIRECTORY"):
        return str(Path(p.split(":")[0]) / SOCKET_NAME)
    if p := env.get("XDG_RUNTIME_DIR"):
        return str(Path(p) / "psn-daemon.sock")
    return str(Path(SYSTEM_RUNTIME_DIR) / SOCKET_NAME)


def candidate_socket_paths(env: Mapping[str, str] | None = None) -> list[str]:
    """The paths ``psn-daemon status`` tries, in order: :func:`default_socket_path`, then the
    system daemon's socket (so a user whose session sets ``$XDG_RUNTIME_DIR`` still finds the
    service's daemon)."""
    out = [default_socket_path(env)]
    system = str(Path(SYSTEM_RUNTIME_DIR) / SOCKET_NAME)
    if system not in out:
        out.append(system)
    return out
