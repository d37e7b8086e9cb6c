"""The :class:`Link` interface: public methods wrap private backend hooks (as python-can's
``BusABC.recv`` wraps ``_recv_internal``), so every backend gets the same checks and errors."""

from __future__ import annotations

import logging
from types import TracebackType

from psn_daemon.errors import LinkIOError

log = logging.getLogger(__name__)


class Link:
    """A bidirectional byte pipe to the board. Context manager; :meth:`close` is idempotent.

    Backends implement :meth:`_read`, :meth:`_write` and :meth:`_close`.

    :raises LinkIOError: from :meth:`read` / :meth:`write` when the port fails or is gone, and
        from any call after :meth:`close`.
    :raises LinkTimeoutError: from :meth:`write` when the port does not accept bytes in time.
    """

    #: the URL or device path the link was opened on
    url: str = ""

    def __init__(self, url: str = "") -> None:
        self.url = url
        self._closed = False

    @property
    def closed(self) -> bool:
        return self._closed

    def read(self, timeout_s: float) -> bytes:
        """Return the bytes available now, waiting up to ``timeout_s`` seconds for the first one.

        Returns ``b""`` when nothing arrived within the timeout (not an error: a quiet board).
        """
        if self._closed:
            raise LinkIOError(f"{self.url}: link is closed")
        return self._read(timeout_s)

    def write(self, data: bytes) -> None:
        """Send all of ``data``."""
        if self._closed:
            raise LinkIOError(f"{self.url}: link is closed")
        self._write(data)

    def close(self) -> None:
        """Release the port. Safe to call more than once, and after the port has vanished."""
        if self._closed:
            return
        self._closed = True
        try:
            self._close()
        except OSError as exc:  # the device may already be gone; closing must not fail
            log.debug("%s: error while closing (ignored): %s", self.url, exc)

    def __enter__(self) -> Link:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # -- backend hooks ------------------------------------------------------------------------

    def _read(self, timeout_s: float) -> bytes:
        raise NotImplementedError

    def _write(self, data: bytes) -> None:
        raise NotImplementedError

    def _close(self) -> None:
        pass
