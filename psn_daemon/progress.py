"""Progress of long offline work on a terminal: a tqdm bar on stderr with count, rate and time left.

The bar is drawn only when stdout and stderr are both terminals and quiet is off; otherwise
:func:`progress` returns a no-op with the same methods and tqdm is not even imported, so
pipes, log files, CI and tests see none of it. ``psn-daemon --quiet`` (or ``-q`` after any
command) switches it off for the process (:func:`set_quiet`). A bar appears only once the
work has run for ``delay_s``, so quick runs print nothing extra, and it is erased when the
work ends, leaving the command's own summary as the last output.

Use::

    from psn_daemon.progress import progress

    with progress(total=n_rows, desc="estimate", unit="row") as bar:
        for chunk in chunks:
            ...
            bar.update(len(chunk))

A line printed while a bar is open goes through ``bar.write(line)`` (stdout; the bar is
cleared and redrawn around it, so neither tears the other).

``update`` costs well under a microsecond, but in a loop of a few microseconds per item call it
once per chunk of items, not per item. While a bar is open, log records go through it (tqdm's
``logging_redirect_tqdm``) so they do not tear the bar.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
from collections.abc import Iterable, Iterator
from typing import Any, Protocol, TextIO, TypeVar

T = TypeVar("T")

#: seconds of work before a bar appears (shorter runs show none); the environment variable
#: ``PSN_PROGRESS_DELAY_S`` overrides it (0: from the start)
DEFAULT_DELAY_S = 0.5

_quiet = False


def set_quiet(quiet: bool) -> None:
    """Switch progress bars off (True) or back on (False) for this process."""
    global _quiet
    _quiet = bool(quiet)


def _is_terminal(stream: TextIO | None) -> bool:
    try:
        return stream is not None and bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


def enabled(quiet: bool | None = None) -> bool:
    """Whether a bar would be drawn: not quiet (``quiet``, else :func:`set_quiet`'s setting),
    and both stdout and stderr are terminals."""
    if _quiet if quiet is None else quiet:
        return False
    return _is_terminal(sys.stdout) and _is_terminal(sys.stderr)


class Progress(Protocol):
    """What :func:`progress` returns (a tqdm bar, or a no-op)."""

    def update(self, n: float = 1) -> Any: ...
    def set_postfix_str(self, s: str = "", refresh: bool = True) -> Any: ...
    def write(self, line: str) -> Any: ...
    def close(self) -> Any: ...
    def __enter__(self) -> Progress: ...
    def __exit__(self, *exc: object) -> Any: ...


class _Silent:
    """The no-op :class:`Progress`."""

    def update(self, n: float = 1) -> None:
        pass

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        pass

    def write(self, line: str) -> None:
        """Print ``line`` to stdout (flushed, as a bar's line would be)."""
        print(line, flush=True)

    def close(self) -> None:
        pass

    def __enter__(self) -> _Silent:
        return self

    def __exit__(self, *exc: object) -> None:
        pass


class _Bar:
    """A tqdm bar on stderr that routes logging through itself while open."""

    def __init__(self, total: float | None, desc: str, unit: str, unit_scale: bool,
                 delay_s: float) -> None:
        from tqdm import tqdm
        from tqdm.contrib.logging import logging_redirect_tqdm

        self._bar = tqdm(total=total, desc=desc, unit=unit, unit_scale=unit_scale, file=sys.stderr,
                         delay=delay_s, leave=False, dynamic_ncols=True, mininterval=0.25)
        self._logs = contextlib.ExitStack()
        self._logs.enter_context(logging_redirect_tqdm(tqdm_class=tqdm))

    def update(self, n: float = 1) -> None:
        self._bar.update(n)

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        self._bar.set_postfix_str(s, refresh=refresh)

    def write(self, line: str) -> None:
        """Print ``line`` to stdout above the bar, which is cleared first and redrawn after."""
        from tqdm import tqdm

        tqdm.write(line, file=sys.stdout)
        sys.stdout.flush()

    def close(self) -> None:
        self._bar.close()
        self._logs.close()

    def __enter__(self) -> _Bar:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _default_delay_s() -> float:
    text = os.environ.get("PSN_PROGRESS_DELAY_S", "")
    try:
        value = float(text)
    except ValueError:
        return DEFAULT_DELAY_S  # unset or not a number: the default, as for any bad setting
    return value if math.isfinite(value) and value >= 0.0 else DEFAULT_DELAY_S


def progress(total: float | None = None, *, desc: str, unit: str = "it", unit_scale: bool = False,
             quiet: bool | None = None, delay_s: float | None = None) -> Progress:
    """A progress bar for ``total`` units of work (None: unknown, then no time left is shown).

    :param desc: what is being done, shown before the bar (e.g. ``"replay"``).
    :param unit: the name of one unit (``"row"``, ``"segment"``, ``"run"``).
    :param unit_scale: show counts with k/M prefixes.
    :param quiet: force quiet (True) or not (False); None follows :func:`set_quiet`.
    :param delay_s: seconds of work before the bar appears (None: :data:`DEFAULT_DELAY_S`,
        or ``PSN_PROGRESS_DELAY_S``).
    :returns: a context manager; ``update(n)`` after every ``n`` units done.
    """
    if not enabled(quiet):
        return _Silent()
    return _Bar(total, desc, unit, unit_scale, _default_delay_s() if delay_s is None else delay_s)


def track(items: Iterable[T], *, total: float | None = None, desc: str, unit: str = "it",
          quiet: bool | None = None, delay_s: float | None = None) -> Iterator[T]:
    """Yield ``items`` while a :func:`progress` bar counts them (``total``: ``len(items)``
    when it has one)."""
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    with progress(total, desc=desc, unit=unit, quiet=quiet, delay_s=delay_s) as bar:
        for item in items:
            yield item
            bar.update(1)
