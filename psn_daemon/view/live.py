"""The live view: subscribe to the daemons' Zenoh topics and draw them with rerun.

Threads: the subscriber hands each sample over to one writer thread through Zenoh's own FIFO
channel (:data:`CHANNEL_CAPACITY` samples, filled on Zenoh's threads without Python's GIL, so
the view's rerun work never holds up Zenoh's reception; a Python callback would wait for the GIL
on every sample). The writer thread wakes every ``batch_period_ms``, takes what arrived, copies
the keys and payloads out, decodes them (:mod:`psn_daemon.publish.encoding`), and logs each
device's batch with one ``send_columns`` per entity (:mod:`psn_daemon.viz.writer`), under the
device's own subtree ``/<device>/...``.

A device's layout (sensor poses, the object, the config's drawing settings) comes from its
``info`` queryable: asked at start for every device already running, and again for a device
whose data arrives first. Until its layout is known a device's data waits, bounded by
:data:`MAX_WAITING` messages (the oldest beyond it are dropped and counted).

Every estimate carries its ``index`` (0, 1, 2, ... per daemon run): a gap is a lost estimate,
counted per device (:attr:`DeviceStats.lost`).
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from psn_daemon.client import StreamFormatError
from psn_daemon.config.rerun import RerunConfig
from psn_daemon.config.zenoh import ZenohConfig
from psn_daemon.publish import encoding as enc

log = logging.getLogger(__name__)

#: samples Zenoh queues for the writer thread (about 30 s of one daemon at 1 kHz: estimate,
#: truth and detail); when it is full Zenoh's reception waits for the writer
CHANNEL_CAPACITY = 100_000
#: messages of a device kept while its layout is not known yet (about 10 s at 1 kHz)
MAX_WAITING = 20_000
#: how long a query for a device's info waits for replies, s
INFO_TIMEOUT_S = 2.0
#: ... and when the writer thread asks for a device whose data came first, s (a reply over a
#: network takes milliseconds)
DRAIN_QUERY_TIMEOUT_S = 0.25
#: at close: the view waits until nothing arrived for this long (data still in flight), s
QUIET_S = 0.3


@dataclass
class DeviceStats:
    """What the view received from one device.

    :param estimates: estimates received.
    :param lost: estimates missing between those received (gaps in ``index``).
    :param details: per-sensor details received.
    :param events: events received.
    :param truth: sim_truth samples received.
    :param dropped: messages dropped while the layout was unknown, or undecodable.
    :param first_index: the first estimate's index (None: none yet).
    :param last_index: the last estimate's index.
    """

    estimates: int = 0
    lost: int = 0
    details: int = 0
    events: int = 0
    truth: int = 0
    dropped: int = 0
    first_index: int | None = None
    last_index: int | None = None


@dataclass
class _Device:
    name: str
    info: enc.DeviceInfo | None = None
    added: bool = False
    next_query: float = 0.0
    stats: DeviceStats = field(default_factory=DeviceStats)
    est: list[Any] = field(default_factory=list)
    det: list[enc.Detail] = field(default_factory=list)
    truth: list[enc.Truth] = field(default_factory=list)
    ev: list[enc.Event] = field(default_factory=list)
    health: enc.HealthReport | None = None
    last_t: int | None = None                   # the last estimate's board time written, µs
    last_seen_t: int | None = None              # ... and received

    def waiting(self) -> int:
        return len(self.est) + len(self.det) + len(self.truth) + len(self.ev)


def layout_of(info: enc.DeviceInfo, base: RerunConfig) -> tuple[Any, Any, RerunConfig]:
    """``(SensorArray, ViewScales | None, drawing settings)`` of a device from its info: the
    published config's YAML where it parses here (then the plot scales and its ``rerun:``
    drawing settings too), else the sensor poses and the object's radius alone."""
    from psn_daemon.model.measurement import SensorArray
    from psn_daemon.viz.batch import ViewScales

    if info.config_yaml:
        try:
            from psn_daemon.config.loader import loads_config

            cfg = loads_config(info.config_yaml, source=f"info of {info.device}")
            drawn = cfg.sections.get("rerun")
            s = base if drawn is None else dataclasses.replace(
                base, geometry_rate_hz=drawn.geometry_rate_hz, trail_s=drawn.trail_s,
                plot_window_s=drawn.plot_window_s, los_length=drawn.los_length)
            return (SensorArray.from_config(cfg),
                    ViewScales.from_config(cfg.filter.rate_hz, cfg.r_diag()), s)
        except Exception as exc:   # a config of another psn version: the poses still draw it
            log.warning("view: %s's config does not load here (%s); drawing it from its sensor "
                        "poses", info.device, exc)
    a = np.array([s.alpha_rad for s in info.sensors])
    arr = SensorArray(names=info.sensor_names, sx=np.array([s.x_mm for s in info.sensors]),
                      sy=np.array([s.y_mm for s in info.sensors]), cos_a=np.cos(a),
                      sin_a=np.sin(a), beta=np.full((len(a), 4), np.nan),   # not drawn
                      radius=float(info.object.get("radius", 30.0)))
    return arr, None, base


class LiveView:
    """Subscribes to ``psn/<device>/**`` and writes every device into one recording.

    :param settings: the outputs (file, server, viewers) and drawing settings.
    :param zc: the Zenoh session: its ``connect`` endpoints (``tcp/HOST:PORT`` of the daemons),
        ``listen`` endpoints (daemons connecting to the view), mode, TLS and access control.
    :param devices: only these devices (default: every device).
    :param announce: where the start-up lines (viewer command, URLs) go.
    :param recording_id: rerun recording id (default: a new random one).
    :raises OSError: no rerun output could be opened.
    :raises psn_daemon.publish.session.ZenohOpenError: the session cannot open here.
    """

    def __init__(self, settings: RerunConfig, zc: ZenohConfig, *, devices: Sequence[str] = (),
                 announce: Callable[[str], None] | None = None,
                 recording_id: str | None = None) -> None:
        from psn_daemon.publish.session import open_session
        from psn_daemon.viz.recording import Recording

        self.settings = settings
        self.only = frozenset(enc.check_device(d) for d in devices)
        self.devices: dict[str, _Device] = {}
        self._arrived = 0                       # samples taken from the channel
        self.bad = 0                            # samples not ours or undecodable
        self._stop = threading.Event()
        self.rec = Recording(settings, recording_id=recording_id)
        for line in self.rec.info.announce:
            (announce or log.warning)(line)
        if not self.rec.info.active:
            raise OSError("no rerun output could be opened: " + "; ".join(self.rec.info.problems))
        try:
            self.session = open_session(zc)
        except BaseException:
            self.rec.close()
            raise
        import zenoh

        self.sub = self.session.declare_subscriber(
            enc.selector("**", next(iter(self.only)) if len(self.only) == 1 else "*"),
            zenoh.handlers.FifoChannel(CHANNEL_CAPACITY))
        self._thread = threading.Thread(target=self._run, name="psn-view-writer", daemon=True)
        self._thread.start()

    # -- start-up ------------------------------------------------------------------------------

    def peers(self) -> int:
        """Zenoh peers this view is connected to now."""
        return len(self.session.info.peers_zid())

    def wait_connected(self, peers: int = 1, timeout_s: float = 10.0) -> bool:
        """Block until ``peers`` Zenoh peers are connected (False on timeout)."""
        end = time.monotonic() + timeout_s
        while self.peers() < peers:
            if time.monotonic() > end:
                return False
            time.sleep(0.02)
        return True

    def query_info(self, device: str = "*", timeout_s: float = INFO_TIMEOUT_S) -> list[str]:
        """Ask ``psn/<device>/info`` and keep each layout that comes back; returns the devices
        that answered."""
        got = []
        for reply in self.session.get(enc.selector("info", device), timeout=timeout_s):
            if reply.ok is None:
                continue
            try:
                info = enc.decode_info(reply.ok.payload.to_bytes())
            except enc.PublishFormatError as exc:
                self.bad += 1
                log.warning("view: an info reply from %s is not understood: %s", reply.ok.key_expr, exc)
                continue
            if self.only and info.device not in self.only:
                continue
            d = self.devices.setdefault(info.device, _Device(info.device))
            d.info = info
            got.append(info.device)
        return got

    def wait_devices(self, names: Sequence[str] | int, timeout_s: float = 10.0) -> list[str]:
        """Query until the named devices (or this many) have answered with their layout;
        returns the devices known (also on timeout)."""
        end = time.monotonic() + timeout_s
        while True:
            self.query_info(timeout_s=min(INFO_TIMEOUT_S, max(0.1, end - time.monotonic())))
            known = [n for n, d in self.devices.items() if d.info is not None]
            done = len(known) >= names if isinstance(names, int) else set(names) <= set(known)
            if done or time.monotonic() > end:
                return known
            time.sleep(0.05)

    # -- writer thread -------------------------------------------------------------------------

    def _run(self) -> None:
        period = self.settings.batch_period_ms * 1e-3
        while True:
            stopping = self._stop.is_set()     # read before the drain: the last one is complete
            if not stopping:
                self._stop.wait(period)
            try:
                self._drain()
            except Exception:  # one bad batch must not end the view
                log.exception("view: writing a batch failed")
            for p in self.rec.check_processes():
                log.error("view: %s", p)
            if stopping:
                return

    def _take(self) -> None:
        """Decode what the channel holds into the devices' queues."""
        recv = self.sub.try_recv
        while (sample := recv()) is not None:
            key, payload = str(sample.key_expr), sample.payload.to_bytes()
            self._arrived += 1
            try:
                name, topic = enc.parse_key(key)
                if self.only and name not in self.only:
                    continue
                d = self.devices.get(name)
                if d is None:
                    d = self.devices[name] = _Device(name)
                if topic == "estimate":
                    e = enc.decode_estimate(payload)
                    s = d.stats
                    # (an index below the last: the daemon restarted, nothing lost)
                    if s.last_index is not None and e.index > s.last_index + 1:
                        s.lost += e.index - s.last_index - 1
                    if s.first_index is None:
                        s.first_index = e.index
                    s.last_index = e.index
                    s.estimates += 1
                    d.est.append(e)
                    d.last_seen_t = e.t_board_us
                elif topic == "detail":
                    d.det.append(enc.decode_detail(payload))
                    d.stats.details += 1
                elif topic == "sim_truth":
                    d.truth.append(enc.decode_truth(payload))
                    d.stats.truth += 1
                elif topic == "event":
                    ev = enc.decode_event(payload)
                    if ev.t_board_us is None and d.last_seen_t is not None:
                        # no board time of its own: the last estimate's before it
                        ev = dataclasses.replace(ev, t_board_us=d.last_seen_t)
                    d.ev.append(ev)
                    d.stats.events += 1
                elif topic == "health":
                    d.health = enc.decode_health(payload)
                elif topic == "info":
                    d.info = enc.decode_info(payload)
            except StreamFormatError as exc:   # every topic's decoding error (PublishFormatError)
                self.bad += 1
                if self.bad in (1, 10, 100) or self.bad % 1000 == 0:
                    log.warning("view: %d samples not understood (last: %s: %s)", self.bad, key, exc)

    def _drain(self) -> None:
        self._take()
        now = time.monotonic()
        for d in self.devices.values():
            if not d.waiting():
                continue
            if d.info is None and now >= d.next_query:
                # At most one short query every 2 s per device (this thread also writes).
                d.next_query = now + 2.0
                self.query_info(d.name, timeout_s=DRAIN_QUERY_TIMEOUT_S)
            if d.info is None:
                self._bound(d)
                continue
            if not d.added:
                arr, scales, _ = layout_of(d.info, self.settings)
                self.rec.add_device(d.name, arr, scales)
                d.added = True
                log.info("view: device %s (%d sensors)", d.name, arr.m)
            self.rec.write(self._batch(d), d.name)

    def _bound(self, d: _Device) -> None:
        """Drop the oldest of a device's waiting messages beyond :data:`MAX_WAITING`."""
        for q in (d.est, d.det, d.truth, d.ev):
            extra = len(q) - MAX_WAITING // 4
            if extra > 0:
                del q[:extra]
                d.stats.dropped += extra
                log.warning("view: no layout from %s yet; %d messages dropped so far", d.name,
                            d.stats.dropped)

    @staticmethod
    def _batch(d: _Device) -> Any:
        from psn_daemon.view.offline import level_name
        from psn_daemon.viz.batch import Batch, DetailColumns, EstimateColumns

        # An event without a board time before any estimate (connect, handshake) takes the
        # first estimate's, so it waits for one.
        first_t = d.est[0].t_board_us if d.est else d.last_t
        ev = [e for e in d.ev if e.t_board_us is not None or first_t is not None]
        d.ev = [e for e in d.ev if e.t_board_us is None and first_t is None]
        ev_t = [e.t_board_us if e.t_board_us is not None else first_t for e in ev]
        b = Batch(
            est=EstimateColumns.from_estimates(d.est) if d.est else None,
            det=DetailColumns.from_details([x.t_board_us for x in d.det], d.det) if d.det else None,
            truth_t_us=np.array([t.t_board_us for t in d.truth], dtype=np.int64) if d.truth else None,
            truth_x=np.array([t.x for t in d.truth]) if d.truth else None,
            ev_t_us=ev_t, ev_level=[level_name(e.level) for e in ev], ev_text=[e.text for e in ev])
        if d.est:
            d.last_t = d.est[-1].t_board_us
        d.est, d.det, d.truth = [], [], []
        return b

    # -- shutdown ------------------------------------------------------------------------------

    def close(self, quiet_s: float = QUIET_S, grace_s: float = 3.0) -> dict[str, DeviceStats]:
        """Wait until nothing arrived for ``quiet_s`` (at most ``grace_s``), stop listening,
        write what is left and finish the outputs (the .rrd footer); the stats per device."""
        end = time.monotonic() + grace_s
        seen = -1
        while time.monotonic() < end:
            if self._arrived == seen:
                break
            seen = self._arrived
            time.sleep(quiet_s)
        self._stop.set()
        self._thread.join()                     # its last drain takes what the channel holds
        self.sub.undeclare()
        self.session.close()
        self.rec.close()
        return {n: d.stats for n, d in self.devices.items()}
