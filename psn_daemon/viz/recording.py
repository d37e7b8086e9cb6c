"""A rerun recording with psn's outputs attached: the .rrd file and/or the gRPC server (in one
``set_sinks`` call: each sink call in rerun replaces the previous ones), the default blueprint,
the static styles, and the viewers. Each device gets its own entity subtree and writer
(:meth:`Recording.add_device`); batches of columns go in through :meth:`Recording.write`.

This is where rerun runs: in ``psn-daemon view`` (:mod:`psn_daemon.view`), its own process, fed
from Zenoh; offline (replay, experiments) in the caller's thread.
"""

from __future__ import annotations

import logging
import time
import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr

from psn_daemon.config.rerun import RerunConfig
from psn_daemon.model.measurement import SensorArray
from psn_daemon.viz import geometry, style, viewer
from psn_daemon.viz.batch import Batch, OpenInfo, ViewScales
from psn_daemon.viz.blueprint import DeviceView, make_blueprint
from psn_daemon.viz.writer import RerunWriter

log = logging.getLogger(__name__)


class Recording:
    """Opens the outputs named by ``settings`` and logs :class:`Batch` es into them.

    Never raises for a bad setting: each one becomes a line in ``info.problems`` (and an ERROR
    log line) and the others carry on.

    :param settings: outputs and drawing settings.
    :param recording_id: rerun recording id (default: a new random one).
    :param devices: devices known at the start, as ``(name, arr, scales)``; their layout is in
        the blueprint the sinks get. More can be added later (:meth:`add_device`).
    :param derive: events derived from the data (:data:`psn_daemon.viz.writer.ALL_DERIVED`).
    """

    def __init__(self, settings: RerunConfig, *, recording_id: str | None = None,
                 devices: Sequence[tuple[str, SensorArray, ViewScales | None]] = (),
                 derive: frozenset[str] = frozenset({"gain", "gated"})) -> None:
        self.settings = settings
        self.derive = derive
        self.info = OpenInfo()
        self.writers: dict[str, RerunWriter] = {}
        self._views: list[DeviceView] = []
        self._viewer_proc: Any = None
        self._web_proc: Any = None
        self._procs_checked = False
        self._t_start = time.monotonic()
        sinks = self._open_sinks()
        self.info.active = bool(sinks)
        if not sinks:
            return
        self.rec = rr.RecordingStream(style.APPLICATION_ID,
                                      recording_id=recording_id or str(uuid.uuid4()))
        for name, arr, scales in devices:
            self._views.append(self._device_view(name, arr, scales))
        bp = make_blueprint(self._views, plot_window_s=settings.plot_window_s) if self._views else None
        self.rec.set_sinks(*sinks, default_blueprint=bp)
        for name, arr, _ in devices:
            self._writer(name, arr)
        # The first TimeColumn/Scalars in a process cost milliseconds: pay that now.
        rr.TimeColumn(style.TIMELINE, duration=np.zeros(1, dtype="timedelta64[us]"))
        self._start_viewers()

    def _device_view(self, name: str, arr: SensorArray, scales: ViewScales | None) -> DeviceView:
        xr, yr = geometry.view_bounds(arr, self.settings.los_length)
        return DeviceView(prefix=style.device_prefix(name), sensor_names=tuple(arr.names),
                          x_range=xr, y_range=yr, scales=scales, title=name)

    def _writer(self, name: str, arr: SensorArray) -> RerunWriter:
        s = self.settings
        w = RerunWriter(self.rec, arr, prefix=style.device_prefix(name),
                        geometry_rate_hz=s.geometry_rate_hz, trail_s=s.trail_s,
                        los_length=s.los_length, derive=self.derive)
        w.log_static()
        self.writers[name] = w
        return w

    def add_device(self, name: str, arr: SensorArray, scales: ViewScales | None = None) -> RerunWriter:
        """A device's writer (made, with its statics, the first time) under ``/<name>``; a new
        device also gets its tab in the blueprint, sent again (a viewer switches to it)."""
        if name in self.writers:
            return self.writers[name]
        self._views.append(self._device_view(name, arr, scales))
        self.rec.send_blueprint(make_blueprint(self._views, plot_window_s=self.settings.plot_window_s),
                                make_active=True, make_default=True)
        return self._writer(name, arr)

    # -- set-up --------------------------------------------------------------------------------

    def _problem(self, text: str) -> None:
        self.info.problems.append(text)
        log.error("rerun: %s", text)

    def _open_sinks(self) -> list[Any]:
        s = self.settings
        sinks: list[Any] = []
        if s.rrd:
            p = Path(s.rrd)
            try:
                p.parent.mkdir(parents=True, exist_ok=True)
                sinks.append(rr.FileSink(str(p)))
                self.info.rrd = str(p)
            except (OSError, RuntimeError) as exc:
                self._problem(f"cannot record to {p}: {exc}; continuing without the .rrd file")
        if s.needs_server:
            port = s.port
            try:
                if port == 0:
                    port = viewer.free_port(s.bind)
                # rerun reports a busy port only asynchronously (a log line, then silence).
                viewer.check_port_free(s.bind, port)
                sinks.append(rr.GrpcServerSink(bind_ip=s.bind, port=port,
                                               server_memory_limit=s.server_memory_limit))
                self.info.port = port
                self.info.url = viewer.grpc_url(viewer.public_host(s.bind), port)
            except OSError as exc:
                self._problem(f"gRPC server: {exc.strerror or exc} (another daemon or viewer on the "
                              f"port? pick one with --rerun-serve PORT); continuing without the "
                              f"live server")
        return sinks

    def _start_viewers(self) -> None:
        s, info = self.settings, self.info
        if info.rrd is not None:
            info.announce.append(f"rerun: recording to {info.rrd} (open with: rerun {info.rrd})")
        if info.url is None:
            if s.spawn_viewer or s.web_viewer_port is not None:
                self._problem("no gRPC server, so no viewer can be started")
            return
        info.announce.append(f"rerun: live view at {info.url}; attach a viewer with: "
                             f"rerun --connect {info.url}")
        if s.bind not in ("127.0.0.1", "::1"):
            log.warning("rerun: the gRPC server listens on %s, not only on loopback", s.bind)
        if s.spawn_viewer:
            try:
                self._viewer_proc = viewer.spawn_native_viewer(info.url)
                info.announce.append("rerun: started a native viewer")
            except (viewer.ViewerUnavailableError, OSError) as exc:
                self._problem(f"not starting a viewer: {exc}; the other outputs carry on "
                              f"(attach later with: rerun --connect {info.url})")
        if s.web_viewer_port is not None:
            try:
                self._web_proc = viewer.serve_web_viewer(s.bind, s.web_viewer_port, info.url)
                info.web_url = viewer.web_url(viewer.public_host(s.bind), s.web_viewer_port, info.url)
                info.announce.append(f"rerun: web viewer at {info.web_url}")
            except (viewer.ViewerUnavailableError, OSError) as exc:
                self._problem(f"web viewer: {exc}; the other outputs carry on")

    # -- data ----------------------------------------------------------------------------------

    def write(self, b: Batch, device: str) -> None:
        """Log one batch (estimates, details, truth, events) of a device already added."""
        w = self.writers[device]
        w.write(b.est, b.det)
        if b.truth_t_us is not None and b.truth_x is not None and len(b.truth_t_us):
            w.write_truth(b.truth_t_us, b.truth_x)
        w.write_events(b.ev_t_us, b.ev_level, b.ev_text)

    def check_processes(self) -> list[str]:
        """Report a viewer process that died soon after its start (checked once, after ~3 s)."""
        if self._procs_checked or time.monotonic() - self._t_start < 3.0:
            return []
        self._procs_checked = True
        new: list[str] = []
        for what, proc in (("native viewer", self._viewer_proc), ("web viewer", self._web_proc)):
            if proc is not None and proc.poll() is not None:
                new.append(f"the {what} exited at once with code {proc.returncode}")
                self._problem(new[-1])
        return new

    def close(self) -> int:
        """Flush, write the .rrd footer, stop the server and the web viewer; rows written."""
        if not self.info.active:
            return 0
        try:
            self.rec.flush(timeout_sec=10.0)
        except Exception as exc:
            log.error("rerun: flush failed: %s", exc)
        self.rec.disconnect()
        viewer.stop_process(self._web_proc)
        self.info.active = False
        return sum(w.rows_written for w in self.writers.values())
