"""Exception tree of psn.

Every error subclasses both :class:`PsnError` and the builtin it most resembles, so callers can
catch either (``except ConfigError`` or ``except ValueError``), as python-can does.
"""

from __future__ import annotations


class PsnError(Exception):
    """Base of every error psn raises on purpose."""


class ConfigError(PsnError, ValueError):
    """A config, scenario or calibration file is malformed.

    The message names the file, the key path and what was expected.
    """

    def __init__(self, message: str, *, path: str | None = None, key: str | None = None) -> None:
        self.path = path
        self.key = key
        where = ""
        if path is not None:
            where = f"{path}: "
        if key is not None:
            where += f"{key}: "
        super().__init__(f"{where}{message}")


class InputError(PsnError, ValueError):
    """An input data file (CSV of signals, sweep) is malformed; the message names the line."""


class LinkOpenError(PsnError, OSError):
    """The board's serial port could not be opened."""


class PortBusyError(LinkOpenError):
    """The board's port is held by another process; :attr:`holder` names it where it can be
    found (``None`` otherwise)."""

    def __init__(self, message: str, holder: str | None = None) -> None:
        super().__init__(message)
        self.holder = holder


class PortNotSerialError(PsnError, OSError):
    """The port path exists but is not a serial device or pty (a regular file, a directory,
    ``/dev/null``): a configuration error, not a board that is away."""


class LinkIOError(PsnError, OSError):
    """Reading from or writing to an open port failed (for example, the USB was unplugged)."""


class LinkTimeoutError(PsnError, TimeoutError):
    """The board did not answer in time."""


class HandshakeError(PsnError, RuntimeError):
    """The board answered, but what it reports does not match the config."""


class CalibrationError(PsnError, ValueError):
    """A sweep cannot determine the sensor parameters, or the fit did not converge."""
