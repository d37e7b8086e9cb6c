"""The observers' publish path: every estimate, the per-sensor detail, events, health, the
simulator's truth and the device's layout on one Zenoh session, under ``psn/<device>/``.

Encodings: :mod:`psn_daemon.publish.encoding` (docs/observers.md). The loop's hooks put at once
and never wait: the publishers drop under congestion (``CongestionControl.DROP``) instead of
blocking, and a put is a copy into Zenoh's queue. The estimate goes out as the controller
datagram's bytes (those the stream sink just packed, when it runs, else packed here); the
detail is packed with one ``struct.pack_into`` into a reused buffer from the
:class:`~psn_daemon.sinks.base.StepDetail` the loop builds, thinned to ``detail_rate_hz`` and
notable steps by a :class:`~psn_daemon.sinks.base.DetailSchedule`.

Health is published from the sink's own thread, once a second and at once when it changes (an
estimate's health differs from the last one, or any event, which includes the daemon's health
transitions): the status document (``status_source``, the daemon's
:meth:`~psn_daemon.daemon.runner.Daemon.snapshot`, set by the daemon) is built there, not in the
loop. The layout (``info``) is answered by a queryable, so a late subscriber gets it.

A put that fails (the session closed under it) is counted and logged once per topic.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from psn_daemon.config.zenoh import ZenohConfig, with_arguments
from psn_daemon.messages import Estimate, Health
from psn_daemon.publish import encoding as enc
from psn_daemon.sinks.base import DetailSchedule, Sink, StepDetail

log = logging.getLogger(__name__)

#: health is published at least this often, s
HEALTH_PERIOD_S = 1.0


class ZenohSink(Sink):
    """Publishes on an open Zenoh session; see the module docstring.

    :param session: the open session (closed by :meth:`close`).
    :param zc: the ``zenoh:`` section (device name, detail rate).
    :param cfg: the loaded :class:`~psn_daemon.config.types.PsnConfig` (layout for ``info``).
    """

    name = "zenoh"
    wants_detail = True
    wants_truth = True
    #: the stream sink, whose packed datagram is reused (set by ``build_sinks``)
    wire_source: Any = None

    def __init__(self, session: zenoh.Session, zc: ZenohConfig, cfg: Any) -> None:
        self._session = session
        self.keys = enc.keys(zc.device)
        self.detail_rate_hz = zc.detail_rate_hz
        #: the daemon's status document, read by the health thread (None: from the estimates)
        self.status_source: Callable[[], dict[str, Any]] | None = None
        self._schedule = DetailSchedule(zc.detail_rate_hz)
        self._est_packer = enc.EstimatePacker()
        self._detail_packer = enc.DetailPacker(len(cfg.sensors))
        self._info = enc.encode_info(enc.info_from_config(cfg, zc.device))
        binary = zenoh.Encoding(enc.ENCODING_BINARY)
        self._json = zenoh.Encoding(enc.ENCODING_JSON)
        drop = zenoh.CongestionControl.DROP

        def publisher(key: str, encoding: zenoh.Encoding) -> Any:
            # not express: a burst (the loop catching up after a stall) goes out in batches
            # rather than one message each, which a two-batch queue would drop
            return session.declare_publisher(key, encoding=encoding, congestion_control=drop,
                                             express=False)

        self._pubs = {t: publisher(getattr(self.keys, t), self._json if t == "health" else binary)
                      for t in ("estimate", "detail", "event", "sim_truth", "health")}
        self._put_estimate = self._pubs["estimate"].put
        self._put_detail = self._pubs["detail"].put
        self._queryable = session.declare_queryable(self.keys.info, self._answer_info)
        #: puts by topic, and failed puts
        self.sent = dict.fromkeys(self._pubs, 0)
        self.n_errors = 0
        self._failed_topics: set[str] = set()
        self.n_info_queries = 0
        self._n_events = 0
        self._health_seen: Health | None = None
        self._last_health: Health = Health.STALE
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._closed = False
        self._thread = threading.Thread(target=self._health_loop, name="psn-zenoh-health",
                                        daemon=True)
        self._thread.start()
        log.info("zenoh: publishing on %s/** (%s)", f"{enc.ROOT}/{zc.device}",
                 ", ".join([f"listen {e}" for e in zc.listen]
                           + [f"connect {e}" for e in zc.connect]) or "no endpoints")

    # -- the loop's hooks (never wait) --------------------------------------------------------

    def on_estimate(self, est: Estimate, detail: StepDetail | None = None) -> None:
        if self._closed:
            return
        src = self.wire_source
        buf = src.wire_of(est) if src is not None else None
        if buf is None:
            buf = self._est_packer.pack(est, time.monotonic_ns())
        try:
            self._put_estimate(buf)
            self.sent["estimate"] += 1
        except Exception as exc:
            self._failed("estimate", exc)
        if detail is not None and self._schedule.due(est.t_board_us, int(est.flags),
                                                     detail.gain_idx):
            data = self._detail_packer.pack(est.index, est.t_board_us, est.t_host_ns, detail)
            try:
                self._put_detail(data)
                self.sent["detail"] += 1
            except Exception as exc:
                self._failed("detail", exc)
        if est.health is not self._health_seen:
            self._health_seen = est.health
            self._wake.set()

    def on_event(self, t_board_us: int | None, level: str, text: str) -> None:
        if self._closed:
            return
        ev = enc.Event(number=self._n_events, t_board_us=t_board_us,
                       t_host_ns=time.monotonic_ns(),
                       level=level if level in enc.LEVELS else "INFO", text=text)
        self._n_events += 1
        self._put("event", enc.encode_event(ev))
        self._wake.set()   # a health transition is an event: publish the health at once

    def on_truth(self, t_board_us: int, x_true: Any) -> None:
        if self._closed:
            return
        self._put("sim_truth", enc.encode_truth(int(t_board_us), [float(v) for v in x_true]))

    def on_reconfig(self, t_host_ns: int, cfg: object) -> None:
        """A reloaded config (SIGHUP): the ``info`` answer follows the new poses and object."""
        self._info = enc.encode_info(enc.info_from_config(cfg, self.keys.device))

    # -- Zenoh's and the sink's own threads ---------------------------------------------------

    def _answer_info(self, query: Any) -> None:
        self.n_info_queries += 1
        try:
            query.reply(self.keys.info, self._info, encoding=self._json)
        except Exception as exc:   # a query whose session went away
            self._failed("info", exc)

    def _health_loop(self) -> None:
        last_t = -HEALTH_PERIOD_S
        last: tuple[Health, tuple[str, ...]] | None = None
        while not self._stop.is_set():
            self._wake.wait(max(0.0, last_t + HEALTH_PERIOD_S - time.monotonic()))
            self._wake.clear()
            if self._stop.is_set():
                break
            report = self._health_report()
            now = time.monotonic()
            key = (report.health, report.reasons)
            if key != last or now - last_t >= HEALTH_PERIOD_S:
                self._put("health", enc.encode_health(report))
                last, last_t = key, now

    def _health_report(self) -> enc.HealthReport:
        src = self.status_source
        doc: dict[str, Any] | None = None
        if src is not None:
            try:
                doc = src()
            except Exception as exc:
                self._failed("status", exc)
        t = time.monotonic_ns()
        if doc is not None:
            try:
                return enc.HealthReport(t_host_ns=t, health=Health[doc["health"]],
                                        reasons=tuple(doc.get("reasons", ())), status=doc)
            except (KeyError, TypeError) as exc:
                self._failed("status", exc)
        h = self._health_seen if self._health_seen is not None else Health.STALE
        return enc.HealthReport(t_host_ns=t, health=h)

    # -- bookkeeping --------------------------------------------------------------------------

    def matched(self, topic: str = "estimate") -> bool:
        """Whether a subscriber to ``topic`` is attached now (Zenoh's matching status)."""
        return bool(self._pubs[topic].matching_status.matching)

    def _put(self, topic: str, data: bytes) -> None:
        try:
            self._pubs[topic].put(data)
            self.sent[topic] += 1
        except Exception as exc:
            self._failed(topic, exc)

    def _failed(self, topic: str, exc: BaseException) -> None:
        self.n_errors += 1
        if topic not in self._failed_topics:
            self._failed_topics.add(topic)
            log.warning("zenoh: %s failed (%s); counting further %s failures silently",
                        topic, exc, topic)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=2.0)
        try:
            self._queryable.undeclare()
            for p in self._pubs.values():
                p.undeclare()
            self._session.close()
        except Exception as exc:
            log.warning("zenoh: closing the session failed: %s", exc)
        log.info("zenoh closed: %s; %d failed", ", ".join(f"{n} {t}" for t, n in self.sent.items()),
                 self.n_errors)


def create(cfg: Any, args: Any = None) -> ZenohSink | None:
    """Registry factory: the Zenoh sink from ``cfg.sections['zenoh']`` and ``psn-daemon run``'s
    ``--zenoh-*`` options; None when disabled, or when the session cannot open here (a port
    taken, an address not on this host), which is logged in one line: the daemon runs on
    without it.

    :raises ConfigError: a value Zenoh refuses (``tls``, ``access_control``, an endpoint).
    """
    from psn_daemon.publish.session import ZenohOpenError, open_session

    zc = with_arguments(cfg.sections.get("zenoh") or ZenohConfig(), args)
    if not zc.enabled:
        log.info("zenoh publishing disabled")
        return None
    try:
        session = open_session(zc)
    except ZenohOpenError as exc:
        log.warning("zenoh: cannot open a session (%s); running without publishing for "
                    "observers", exc)
        return None
    try:
        return ZenohSink(session, zc, cfg)
    except BaseException:
        session.close()
        raise
