"""systemd ``sd_notify`` over ``$NOTIFY_SOCKET``, without libsystemd.

The protocol is one datagram of ``KEY=VALUE`` lines to the Unix socket named by
``$NOTIFY_SOCKET`` (a path, or ``@name`` for the abstract namespace). With
``Type=notify`` systemd waits for ``READY=1``; ``STATUS=...`` shows in ``systemctl status``;
with ``WatchdogSec=`` it expects ``WATCHDOG=1`` at least every ``$WATCHDOG_USEC`` µs.
Without ``$NOTIFY_SOCKET`` every call is a cheap no-op.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Mapping

log = logging.getLogger(__name__)


class Notifier:
    """Sends sd_notify datagrams. Failures are logged once and never raised: a daemon must
    not stop because its supervisor's socket went away."""

    def __init__(self, env: Mapping[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        addr = env.get("NOTIFY_SOCKET", "")
        self._addr = "\0" + addr[1:] if addr.startswith("@") else addr
        self._sock: socket.socket | None = None
        self._warned = False
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        ok_pid = not pid or pid == str(os.getpid())
        #: seconds between WATCHDOG=1 pings (half systemd's timeout), or None when not asked
        self.watchdog_interval_s: float | None = (
            int(usec) * 1e-6 / 2.0 if usec.isdigit() and int(usec) > 0 and ok_pid else None)

    @property
    def enabled(self) -> bool:
        return bool(self._addr)

    def notify(self, **fields: str | int) -> bool:
        """Send ``KEY=VALUE`` lines, e.g. ``notify(READY=1, STATUS="streaming")``.

        :returns: True if a datagram was sent.
        """
        if not self._addr:
            return False
        msg = "\n".join(f"{k}={v}" for k, v in fields.items()).encode()
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.sendto(msg, self._addr)
            return True
        except OSError as exc:
            if not self._warned:
                log.warning("cannot notify systemd at %r: %s", self._addr.replace("\0", "@"), exc)
                self._warned = True
            return False

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
