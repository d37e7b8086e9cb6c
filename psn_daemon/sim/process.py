"""The simulated board in its own process: what ``psn-daemon run --sim`` starts.

A :class:`~psn_daemon.sim.board.SimBoard` in the daemon's own process shares its GIL: the
board's thread, which builds and writes 1000 frames a second, then delays the loop and raises
its p99. A real board is another device, so a bench test should have the board in another
process too: this runs ``psn-daemon sim`` as a child, reads the port it prints, and is told
when the scenario has been streamed.

The child exits when its parent does (it watches its parent's pid), so a daemon killed outright
leaves no board streaming into a pty nobody reads.
"""

from __future__ import annotations

import contextlib
import logging
import os
import subprocess
import sys
import threading
from pathlib import Path

from psn_daemon.errors import PsnError

log = logging.getLogger(__name__)

#: the child prints this line on stdout once the scenario's duration_s has been streamed
END_LINE = "end"
#: seconds the child may take to start (imports, scenario) before it is given up
START_TIMEOUT_S = 60.0


class SimProcessError(PsnError, RuntimeError):
    """The simulated board's process did not start (the message has its last words)."""


class SimBoardProcess:
    """``psn-daemon sim`` as a child process, with the :class:`SimBoard` interface the daemon's
    CLI uses: :attr:`port`, :attr:`finished`, :meth:`start`, :meth:`stop`.

    :param scenario: the scenario YAML.
    :param fast: pace by the reader's speed instead of real time.
    :param link: keep a symlink to the board's pty at this path.
    """

    def __init__(self, scenario: str | Path, *, fast: bool = False, link: str | None = None) -> None:
        self.scenario = Path(scenario)
        self.fast = fast
        self.link = link
        self.finished = threading.Event()
        self.port = ""
        self.proc: subprocess.Popen[str] | None = None
        self._reader: threading.Thread | None = None
        self._stopping = False

    def start(self) -> SimBoardProcess:
        """Start the child and wait for its port.

        :raises SimProcessError: the child exited (bad scenario, ...) or did not answer in time.
        """
        cmd = [sys.executable, "-m", "psn_daemon.cli.main", "sim", "--scenario", str(self.scenario),
               "--report-end", "--exit-with-parent", str(os.getpid())]
        if self.fast:
            cmd.append("--fast")
        if self.link:
            cmd += ["--link", self.link]
        # Its own process group: a Ctrl-C at the terminal stops the daemon, which then stops
        # the board, in that order (the daemon's shutdown still talks to it).
        self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, process_group=0)
        assert self.proc.stdout is not None
        got: list[str] = []
        t = threading.Thread(target=lambda: got.append(self.proc.stdout.readline()),  # type: ignore[union-attr]
                             daemon=True)
        t.start()
        t.join(START_TIMEOUT_S)
        line = got[0].strip() if got else ""
        if not line:
            self._kill()
            err = self._stderr_tail()
            raise SimProcessError(f"the simulated board ({self.scenario}) did not start"
                                  + (f": {err}" if err else f" within {START_TIMEOUT_S:g} s"))
        self.port = line
        self._reader = threading.Thread(target=self._watch, name="sim-board-process", daemon=True)
        self._reader.start()
        threading.Thread(target=self._relay_stderr, name="sim-board-stderr", daemon=True).start()
        log.info("simulated board in process %d on %s", self.proc.pid, self.port)
        return self

    def _watch(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for line in self.proc.stdout:
            if line.strip() == END_LINE:
                self.finished.set()
        code = self.proc.wait()
        if not self._stopping:
            log.error("the simulated board's process exited (code %d); the daemon sees a board "
                      "that went away", code)

    def _relay_stderr(self) -> None:
        """The child's log and summary lines, into this process's log."""
        assert self.proc is not None and self.proc.stderr is not None
        for line in self.proc.stderr:
            if line.strip():
                log.info("%s", line.rstrip())

    def _stderr_tail(self) -> str:
        if self.proc is None or self.proc.stderr is None:
            return ""
        with contextlib.suppress(OSError, ValueError):
            lines = [x for x in self.proc.stderr.read().splitlines() if x.strip()]
            return lines[-1] if lines else ""
        return ""

    def _kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()

    def stop(self, timeout_s: float = 10.0) -> None:
        """Stop the child (SIGTERM, then SIGKILL after ``timeout_s``); idempotent."""
        self._stopping = True
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.terminate()
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            log.warning("the simulated board's process did not stop in %g s; killed", timeout_s)
            self._kill()
        if self._reader is not None:
            self._reader.join(2.0)
