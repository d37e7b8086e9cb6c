"""The real-time loop: open the port, handshake, stream frames through the pipeline into the
sinks, and survive everything the line can do.

One thread, driven by frame arrival: ``link.read`` returns as soon as bytes arrive (or after
``read_timeout_s``), the bytes go straight into :meth:`Pipeline.feed`, and the sinks' hooks are
called from there. Everything else (health, status line, watchdog, SIGHUP reload, the
re-handshake of a silent or rebooted board) happens in a ~10 Hz housekeeping tick, never per
frame. Faults and what the loop does:

- **Port gone** (USB unplugged, pty closed): :class:`LinkIOError`. Logged once, health STALE,
  the port is reopened with exponential backoff plus jitter (reset by the first good frame),
  re-handshaken, and the filter re-initialised.
- **Port that is not a serial device** (a regular file, ``/dev/null``):
  :class:`PortNotSerialError` propagates out of :meth:`Daemon.run` (the CLI exits 2).
- **Port held by another process** at start-up: :class:`PortBusyError` (naming the holder)
  propagates, unless ``wait_for_port``; once the daemon has been connected, a busy port (a
  modem manager probing a re-plugged device) is retried like an absent one.
- **Garbage, CRC errors, lost frames**: counted by the decoder, which resynchronises on the
  next delimiter; a lost frame is a longer prediction.
- **Board reboot**: the pipeline sees the sequence/time restart and re-initialises (health
  WARN for the monitor's window); a board left idle by its reboot (a STATUS says IDLE after a
  reboot was seen, or its uptime went back) is re-handshaken on the open port at once. A board
  that reports IDLE without having rebooted (stopped by something else) is re-handshaken once
  it has stayed idle, or silent, for ``restart_after_s``.
- **Config that does not match the board**: :class:`HandshakeError` propagates out of
  :meth:`Daemon.run` (the CLI exits non-zero with the message).
"""

from __future__ import annotations

import gc
import logging
import math
import os
import random
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from firmware_protocol import BoardState, Stop
from psn_daemon.config.board import board_config
from psn_daemon.config.types import PsnConfig
from psn_daemon.daemon.handshake import Commander, handshake
from psn_daemon.daemon.health import HealthMonitor
from psn_daemon.daemon.notify import Notifier
from psn_daemon.daemon.pipeline import Pipeline
from psn_daemon.daemon.status_server import STATUS_VERSION, StatusServer
from psn_daemon.errors import (
    ConfigError,
    LinkIOError,
    LinkOpenError,
    LinkTimeoutError,
    PortBusyError,
    PsnError,
)
from psn_daemon.link import open_link
from psn_daemon.link.backoff import Backoff
from psn_daemon.link.base import Link
from psn_daemon.messages import Health
from psn_daemon.sinks.base import Sink

log = logging.getLogger(__name__)

#: housekeeping period (health, watchdog, reload, re-handshake checks), s
TICK_S = 0.1
#: period of the ``on_status`` callback (the CLI's live status line), s
STATUS_PERIOD_S = 0.5
#: once ``stop_when`` holds, the loop reads on until a read times out empty (what the board
#: wrote before it finished is still in the port's buffer), for at most this long, s
DRAIN_MAX_S = 1.0


def freeze_heap() -> None:
    """Collect once, then exempt everything alive from future garbage collections.

    By the time the loop starts, the heap holds every imported module (numpy, scipy, yaml, the
    sinks' libraries), the config and the sinks: some 40 000 container objects that live as long
    as the process. Python's cyclic collector would still walk all of them in each full
    (generation 2) collection, milliseconds of work landing on whichever frame triggered it: a
    latency spike and, at 1 kHz, a backlog of frames. After :func:`gc.freeze` they sit in the
    permanent generation and a full collection walks only what the loop allocated since.
    Reference counting, which frees almost everything the loop creates, is unaffected.
    """
    gc.collect()
    gc.freeze()


def restart_keys(old: PsnConfig, new: PsnConfig) -> list[str]:
    """Sections of ``new`` that differ from ``old`` and that a reload does not apply: the
    ``board:`` link and the sinks' sections (``stream``, ``record``, ``rerun``...) are set up
    once at start-up. (A change of the sensors themselves, names or order, is refused by
    :meth:`Pipeline.set_filter_config`.)"""
    keys = sorted(set(old.sections) | set(new.sections))
    return [k for k in keys if old.sections.get(k) != new.sections.get(k)]


class _Cancelled(Exception):  # noqa: N818 - control flow inside the loop, never escapes
    """A stop was requested while the handshake was waiting for the board."""


class _Rehandshake(Exception):  # noqa: N818 - control flow inside the loop, never escapes
    """The open board needs a new handshake (it rebooted idle or fell silent)."""


class Daemon:
    """The psn daemon for one board.

    :param cfg: the loaded config.
    :param port: device path or pyserial URL of the board (the ``board.port`` key or
        ``--port``).
    :param sinks: built by :func:`psn_daemon.sinks.registry.build_sinks`; closed by :meth:`run`.
    :param config_path: the file SIGHUP re-reads (None: reload is refused with a log line).
    :param status_socket: Unix socket path of the status server (None: no server).
    :param status_group: group that may read the status socket (mode 0660); None: 0600.
    :param notifier: systemd notification (default: from the environment).
    :param on_status: called every :data:`STATUS_PERIOD_S` with :meth:`snapshot` (status line).
    :param read_timeout_s: longest block in ``link.read``; bounds stop and tick latency, s.
    :param rng: jitter source of the reconnect backoff.
    :param wait_for_port: a port held by another process at start-up is waited for (retried
        with backoff) instead of being fatal.
    :param stop_when: polled at every housekeeping tick, before the board checks; once True,
        the loop processes what is left in the port's buffer (until a read times out empty, at
        most :data:`DRAIN_MAX_S`) and stops as on :meth:`request_stop` (``run --sim``: the
        scenario is complete).
    """

    def __init__(self, cfg: PsnConfig, port: str, *, sinks: Sequence[Sink] = (),
                 config_path: str | Path | None = None, status_socket: str | None = None,
                 status_group: str | None = None,
                 notifier: Notifier | None = None,
                 on_status: Callable[[dict[str, Any]], None] | None = None,
                 read_timeout_s: float = 0.02, rng: random.Random | None = None,
                 wait_for_port: bool = False,
                 stop_when: Callable[[], bool] | None = None) -> None:
        self.cfg = cfg
        self.board = board_config(cfg)
        self.port = port
        self.sinks = tuple(sinks)
        self.config_path = str(config_path) if config_path is not None else None
        self.status_socket = status_socket
        self.status_group = status_group
        self.notifier = notifier or Notifier()
        self.on_status = on_status
        self.read_timeout_s = read_timeout_s
        self.pipeline = Pipeline(cfg, sinks=self.sinks)
        for s in self.sinks:  # a sink that publishes the health reads the status in its own thread
            if hasattr(s, "status_source"):
                s.status_source = self.snapshot
        self.pipeline.health_check = self._health_now
        self.wait_for_port = wait_for_port
        self.stop_when = stop_when
        self._drain_until: float | None = None
        rate = self.board.rate_hz if self.board.rate_hz is not None else cfg.filter.rate_hz
        self.rate_hz = rate
        stale_s = self.board.stale_periods / rate
        self.monitor = HealthMonitor(len(cfg.sensors), stale_after_s=stale_s)
        #: silence on an open, started link after which the board is re-handshaken, s
        self.restart_after_s = max(1.0, 4 * stale_s)
        self.backoff = Backoff(self.board.reconnect_initial_s, self.board.reconnect_max_s, rng=rng)
        self.link_state = "connecting"
        self.handshake_error: str | None = None
        self.n_connects = 0
        self.n_disconnects = 0
        self.n_handshakes = 0
        self.n_reloads = 0
        self._stop = False
        self._reload = False
        self._ready_sent = False
        self._t_start = time.monotonic()
        self._tick_at = 0.0
        self._status_at = 0.0
        self._watchdog_at = 0.0
        self._last_health: Health | None = None
        self._handshake_t = 0.0
        self._est_at_handshake = 0
        self._last_status_seen: object = None
        self._reboots_at_handshake = 0
        self._idle_since: float | None = None
        self._status_uptime_us = 0
        self._down_logged = False
        self._server: StatusServer | None = None
        self._rates_prev: tuple[float, int, int] = (self._t_start, 0, 0)
        self.rates = {"frames_hz": 0.0, "estimates_hz": 0.0}

    # -- control (safe to call from signal handlers: they only set flags) ---------------------

    def request_stop(self) -> None:
        """Stop at the next loop iteration: STOP to the board, sinks closed, :meth:`run` returns 0."""
        self._stop = True

    def request_reload(self) -> None:
        """Re-read the config file at the next tick and apply its ``filter:``, ``object:`` and
        the sensors' poses, calibrations (its ``calibration:`` file re-read) and noise, the
        filter state carried over; changes to ``board:`` and the sinks' sections need a restart
        (a WARN event names them), and a changed set of sensors refuses the reload."""
        self._reload = True

    # -- main loop ------------------------------------------------------------------------------

    def run(self) -> int:
        """Run until :meth:`request_stop`; returns the exit code (0).

        :raises HandshakeError: the board does not match the config (fatal).
        :raises ConfigError: the ``board.channels`` mapping does not fit the sensors.
        """
        try:
            if self.status_socket:
                try:
                    self._server = StatusServer(self.status_socket, self.snapshot,
                                                group=self.status_group)
                except OSError as exc:
                    raise PsnError(f"cannot serve status at {self.status_socket}: {exc}") from exc
            freeze_heap()
            while not self._stop:
                try:
                    self._session()
                except _Cancelled:
                    break
                except LinkOpenError as exc:
                    if (isinstance(exc, PortBusyError) and not self.wait_for_port
                            and self.n_connects == 0):
                        raise PortBusyError(f"{exc}; give --wait-for-port to wait until it is "
                                            "free", exc.holder) from exc
                    self.handshake_error = None  # the port is gone: STALE, not ERROR
                    self._down("port unavailable", exc)
                except LinkTimeoutError as exc:
                    self.handshake_error = str(exc)
                    self._down("handshake failed", exc)
                except LinkIOError as exc:
                    self.handshake_error = None
                    self._down("port lost", exc)
                if not self._stop:
                    self._sleep(self.backoff.next())
            return 0
        except PsnError as exc:
            self.notifier.notify(STATUS=f"error: {exc}"[:200])
            raise
        finally:
            self.link_state = "stopped"
            gc.unfreeze()  # an embedding process gets its heap back under normal collection
            self.notifier.notify(STOPPING=1, STATUS="stopping")
            if self._server is not None:
                self._server.close()
            from psn_daemon.sinks.registry import close_sinks

            close_sinks(self.sinks)
            self.notifier.close()
            c = self.pipeline.refresh_counters()
            log.info("stopped: %d frames, %d estimates, %d CRC errors, %d lost frames, "
                     "%d reconnects", c.frames, c.estimates, c.crc_errors, c.lost_frames,
                     max(0, self.n_connects - 1))

    def _session(self) -> None:
        self._set_state("connecting")
        link = open_link(self.port, self.board.baudrate)
        with link:
            self.n_connects += 1
            cmd = Commander(link)
            self.pipeline.resync()
            try:
                self._handshake(link, cmd)
                while not self._stop:
                    try:
                        self._stream(link)
                    except _Rehandshake as why:
                        self.pipeline.event("WARN", f"re-handshaking the board: {why}")
                        self._handshake(link, cmd)
            finally:
                if self._stop:
                    try:
                        cmd.send(Stop())
                        log.info("sent STOP to the board")
                    except (LinkIOError, LinkTimeoutError) as exc:
                        log.info("could not send STOP (%s)", exc)

    def _handshake(self, link: Link, cmd: Commander) -> None:
        self._set_state("handshake")
        self.n_handshakes += 1
        info = handshake(link, self.pipeline, cmd, poll=self._poll)
        self.handshake_error = None
        self._down_logged = False
        now = time.monotonic()
        self.monitor.forget_silence(now)
        self._handshake_t = now
        self._est_at_handshake = self.pipeline.counters.estimates
        self._last_status_seen = self.pipeline.last_status
        self._reboots_at_handshake = self.pipeline.counters.reboots
        self._idle_since = None
        self._status_uptime_us = 0
        self._set_state("streaming")
        self.pipeline.event("INFO", f"connected to board {info.board_id} on {self.port}")
        if not self._ready_sent:
            self._ready_sent = True
            self.notifier.notify(READY=1, STATUS=f"streaming from {self.port}")

    def _poll(self) -> None:
        """Between handshake reads: keep ticking (watchdog, status) and honour a stop."""
        if self._stop:
            raise _Cancelled
        t = time.monotonic()
        if t >= self._tick_at:
            self._tick(t)

    def _stream(self, link: Link) -> None:
        read = link.read
        feed = self.pipeline.feed
        now_ns = time.monotonic_ns
        timeout = self.read_timeout_s
        clock = time.monotonic
        c = self.pipeline.counters
        backoff_reset = False
        while not self._stop:
            data = read(timeout)
            if data:
                feed(data, now_ns())
                if not backoff_reset and c.estimates > self._est_at_handshake:
                    self.backoff.reset()  # the first good frame after a (re)connect
                    backoff_reset = True
            elif self._drain_until is not None:
                self.request_stop()  # stop_when held and the port's buffer is empty
                break
            t = clock()
            if t >= self._tick_at:
                self._tick(t)
                if self._stop or self._drain_until is not None:
                    continue  # no board checks while draining: the board is done
                self._check_board(t)

    def _check_board(self, t: float) -> None:
        """Raise :class:`_Rehandshake` if the started board is idle or has gone silent.

        IDLE right after a reboot (seen by the pipeline, or the STATUS uptime went back) is
        re-handshaken at once; IDLE without a reboot only after ``restart_after_s`` of it, so
        that whoever stopped the board (``run --sim`` at the end of its scenario) gets to stop
        the daemon first."""
        st = self.pipeline.last_status
        rebooted = False
        if st is not None and st is not self._last_status_seen:
            self._last_status_seen = st
            rebooted = st.uptime_us < self._status_uptime_us
            self._status_uptime_us = st.uptime_us
            if st.state == BoardState.IDLE:
                if self._idle_since is None:
                    self._idle_since = t
            else:
                self._idle_since = None
        if self._idle_since is not None and t - self._handshake_t > 0.5:
            rebooted = rebooted or self.pipeline.counters.reboots > self._reboots_at_handshake
            if rebooted:
                raise _Rehandshake("the board reports IDLE after a reboot")
            idle = t - self._idle_since
            if idle >= self.restart_after_s:
                raise _Rehandshake(f"the board has reported IDLE for {idle:.1f} s (stopped)")
        silent = self.monitor.silent_for(t)
        if silent > self.restart_after_s and t - self._handshake_t > self.restart_after_s:
            raise _Rehandshake(f"no samples for {silent:.1f} s")

    def _down(self, what: str, exc: BaseException) -> None:
        if self.link_state == "streaming":
            self.n_disconnects += 1
        self._set_state("down")
        if not self._down_logged:
            self._down_logged = True
            self.pipeline.event("WARN" if what != "handshake failed" else "ERROR",
                                f"{what}: {exc}; retrying with backoff")
        else:
            log.debug("%s: %s", what, exc)
        if not self._ready_sent:
            # Do not hold up boot while the board is unplugged: the daemon itself is up.
            self._ready_sent = True
            self.notifier.notify(READY=1, STATUS=f"waiting for the board: {what}")
        self._tick(time.monotonic())

    def _sleep(self, delay_s: float) -> None:
        """Wait ``delay_s`` seconds while still ticking (status, watchdog, reload, stop)."""
        end = time.monotonic() + delay_s
        while not self._stop:
            rem = end - time.monotonic()
            if rem <= 0:
                return
            time.sleep(min(TICK_S, rem))
            self._tick(time.monotonic())

    def _set_state(self, state: str) -> None:
        if state != self.link_state:
            log.debug("link %s -> %s", self.link_state, state)
            self.link_state = state

    # -- housekeeping ---------------------------------------------------------------------------

    def _evaluate_health(self, t: float, link_state: str, handshake_error: str | None) -> Health:
        """Evaluate the health monitor, stamp the result on the pipeline, publish a change."""
        p = self.pipeline
        c = p.refresh_counters()
        st = p.last_status
        board_errs = (st.overruns + st.dropped_tx) if st is not None else 0
        h = self.monitor.evaluate(t, link_state, handshake_error, c, board_errs,
                                  c.estimates - p.estimates_at_reinit)
        p.health = h
        if h != self._last_health:
            text = f"health {h.name}" + (f": {'; '.join(self.monitor.reasons)}"
                                         if self.monitor.reasons else "")
            level = {Health.OK: "INFO", Health.WARN: "WARN", Health.STALE: "WARN"}.get(h, "ERROR")
            if self._last_health is not None or h != Health.STALE:
                p.event(level, text)
            self._last_health = h
            self.notifier.notify(STATUS=text[:200])
        return h

    def _health_now(self) -> Health:
        """The pipeline's call when a sample arrives while the health says STALE (the first
        samples after a start, a reconnect or a stall): samples flow, so the health is
        evaluated now instead of at the next tick, and this estimate carries the result. A
        board streaming during the handshake (after START's ACK) counts as streaming."""
        state = self.link_state
        err = self.handshake_error
        if state == "handshake":
            state, err = "streaming", None
        return self._evaluate_health(time.monotonic(), state, err)

    def _tick(self, t: float) -> None:
        self._tick_at = t + TICK_S
        p = self.pipeline
        c = p.counters
        self._evaluate_health(t, self.link_state, self.handshake_error)
        if self._drain_until is None and self.stop_when is not None and self.stop_when():
            self._drain_until = t + DRAIN_MAX_S
        if self._drain_until is not None and (t >= self._drain_until
                                              or self.link_state != "streaming"):
            self.request_stop()
        if self._reload:
            self._do_reload()
        wd = self.notifier.watchdog_interval_s
        if wd is not None and t >= self._watchdog_at:
            self._watchdog_at = t + wd
            self.notifier.notify(WATCHDOG=1)
        if t >= self._status_at:
            t0, f0, e0 = self._rates_prev
            dt = t - t0
            if dt > 0:
                self.rates = {"frames_hz": (c.frames - f0) / dt,
                              "estimates_hz": (c.estimates - e0) / dt}
            self._rates_prev = (t, c.frames, c.estimates)
            self._status_at = t + STATUS_PERIOD_S
            if self.on_status is not None:
                self.on_status(self.snapshot())

    def _do_reload(self) -> None:
        self._reload = False
        if not self.config_path:
            log.warning("SIGHUP: no config file to reload")
            return
        from psn_daemon.config import load_config

        try:
            new = load_config(self.config_path)
        except ConfigError as exc:
            self.pipeline.event("ERROR", f"SIGHUP: config not reloaded, keeping the old tuning: {exc}")
            return
        old = self.cfg
        try:
            self.pipeline.set_filter_config(new)
        except ConfigError as exc:
            self.pipeline.event("ERROR", f"SIGHUP: config not reloaded, keeping the old one: {exc}")
            return
        self.cfg = self.pipeline.cfg
        self.n_reloads += 1
        t = time.monotonic_ns()
        for s in self.sinks:  # a recorder marks the point, so that replay swaps there too
            hook = getattr(s, "on_reconfig", None)
            if hook is not None:
                try:
                    hook(t, new)
                except Exception:
                    log.exception("sink %s failed in on_reconfig", getattr(s, "name", s))
        changed = [n.name for n, o in zip(new.sensors, old.sensors, strict=True) if n != o]
        what = "filter tuning" + (f" and the sensor model of {', '.join(changed)}" if changed
                                  else "") + (" and the object" if new.object != old.object else "")
        self.pipeline.event("INFO", f"SIGHUP: {what} reloaded from {self.config_path}")
        kept = restart_keys(old, new)
        if kept:
            self.pipeline.event("WARN", f"SIGHUP: {', '.join(kept)} changed in {self.config_path}; "
                                        "not applied until the daemon restarts")

    def snapshot(self) -> dict[str, Any]:
        """Everything ``psn-daemon status`` prints, as a JSON-able dict."""
        p = self.pipeline
        c = p.counters
        p50, p99 = p.latency.percentiles_us((50.0, 99.0))
        info = p.info
        st = p.last_status
        est = p.last_estimate
        doc: dict[str, Any] = {
            "version": STATUS_VERSION,
            "pid": os.getpid(),
            "uptime_s": round(time.monotonic() - self._t_start, 3),
            "config": self.config_path or self.cfg.source,
            "port": self.port,
            "link": self.link_state,
            "health": self.monitor.health.name,
            "reasons": list(self.monitor.reasons),
            "handshake_error": self.handshake_error,
            "connects": self.n_connects,
            "disconnects": self.n_disconnects,
            "handshakes": self.n_handshakes,
            "reloads": self.n_reloads,
            "rate_hz": self.rate_hz,
            "rates": {k: round(v, 1) for k, v in self.rates.items()},
            "counters": c.as_dict(),
            "decoder": p.decoder_stats(),
            "loop_us": {"p50": p50, "p99": p99, "max": p.latency.max_us(),
                        "n": p.latency.count},
            "sinks": [getattr(s, "name", type(s).__name__) for s in self.sinks],
            "board": None if info is None else {
                "board_id": info.board_id, "firmware": ".".join(map(str, info.firmware_version)),
                "protocol_version": info.protocol_version, "n_channels": info.n_channels,
                "adc_bits": info.adc_bits, "full_scale_mv": info.full_scale_mv,
                "gains": list(info.gains), "max_rate_hz": info.max_rate_hz,
                "simulated": info.simulated},
            "board_status": None if st is None else {
                "uptime_s": st.uptime_us * 1e-6, "overruns": st.overruns,
                "dropped_tx": st.dropped_tx, "rx_errors": st.rx_errors,
                "state": st.state.name, "rate_hz": st.rate_hz},
            "estimate": None if est is None else {
                "seq": est.seq, "t_board_us": est.t_board_us, "x": est.x.tolist(),
                "sigma": [math.sqrt(v) if v >= 0.0 else math.nan
                          for v in est.P.diagonal().tolist()],
                "nis": est.nis, "n_used": est.n_used, "flags": int(est.flags),
                "track": est.track.name, "track_age_s": est.track_age_s},
            "track": self._track_doc(),
        }
        return doc

    def _track_doc(self) -> dict[str, Any]:
        """The supervisor's state at the last estimate, its recognition (class, probability,
        size and sigma; the candidate models) and its counters."""
        p = self.pipeline
        est = p.last_estimate
        sup = p.estimator.sup
        return {"state": None if est is None else est.track.name,
                "age_s": None if est is None else est.track_age_s,
                "object_class": None if est is None else est.object_class.name,
                "object_p": None if est is None else est.object_p,
                "size": None if est is None else est.size,
                "size_sigma": None if est is None else est.size_sigma,
                "candidates": list(self.cfg.object.candidates) or [self.cfg.object.model],
                "acquisitions": sup.acquisitions, "reacquisitions": sup.reacquisitions,
                "diverged": sup.diverged, "stuck_sensors": [
                    s.name for s, stuck in zip(self.cfg.sensors, sup.stuck, strict=True) if stuck]}
