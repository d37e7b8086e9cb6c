"""Turn batches of estimates into rerun rows: the one logging code behind the live view
(``psn-daemon view``), replay and the offline experiment writer.

Input is columnar (numpy arrays of N samples), and every entity of a batch goes out in one
``rec.send_columns`` with rerun's own archetypes (``rr.Scalars.columns``,
``rr.Transform3D.columns``, ``rr.LineStrips2D.columns(...).partition(...)``), as rerun's
examples log high-rate data: the scalars of every estimate, those of the rows with step detail,
and the gripper view, which is redrawn at ``geometry_rate_hz`` of *board* time, not per sample.
All times are board time, µs, stored on the ``board_time`` duration timeline (ns, exact).
Lengths mm, signals mV; the state is ``[q1, q1_dot, q2, q2_dot, lambda]`` in the gripper frame G.

Every path of one device is under its own subtree (``prefix``, e.g. ``/psn4``), so several
devices share one recording and one viewer.

Not thread-safe: one writer is driven by one thread (``set_time`` in rerun is thread-local).
"""

from __future__ import annotations

import collections
import logging

import numpy as np
import rerun as rr
from numpy.typing import NDArray
from scipy.special import chdtri

from psn_daemon.config.types import STATE_NAMES
from psn_daemon.messages import EstimateFlag, Health, TrackState
from psn_daemon.model.measurement import SensorArray
from psn_daemon.viz import geometry, style
from psn_daemon.viz.batch import TRUTH_PERIOD_US, DetailColumns, EstimateColumns

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Derived event kinds: gain switches and gating/out-of-model edges come from the step detail;
#: re-inits and health changes from the estimates' flags (only when the daemon doesn't report
#: them itself).
ALL_DERIVED = frozenset({"gain", "gated", "reinit", "health"})
#: At most this many derived events per kind and batch; the rest are summarised in one line.
MAX_EVENTS_PER_BATCH = 20
#: The track state plot's legend: the numbers of :class:`~psn_daemon.messages.TrackState`.
TRACK_LEGEND = "track " + " ".join(f"{int(s)} {s.name}" for s in TrackState)
#: A 2σ ellipse whose largest semi-axis is below this is also drawn magnified, mm.
MIN_VISIBLE_MM = 4.0


def _mat3(L: FloatArray) -> NDArray[np.float64]:
    """A 2×2 linear map of the plane as rerun's 3×3 (z untouched)."""
    m = np.eye(3)
    m[:2, :2] = L
    return m


def _tc(t_us: IntArray) -> rr.TimeColumn:
    return rr.TimeColumn(style.TIMELINE, duration=np.asarray(t_us, dtype=np.int64).astype("timedelta64[us]"))


def _rgba(rgb: tuple[int, ...], alpha: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """(n, 4) uint8 colours: ``rgb`` with per-row ``alpha``."""
    out = np.empty((len(alpha), 4), dtype=np.uint8)
    out[:, :3] = rgb[:3]
    out[:, 3] = alpha
    return out


class RerunWriter:
    """Logs one device's data into a :class:`rerun.RecordingStream` (which owns the sinks).

    :param rec: the recording stream.
    :param arr: the sensors (poses in G, radius) for the gripper view.
    :param prefix: the device's entity subtree (``style.device_prefix``); "" for none.
    :param geometry_rate_hz: redraw rate of the gripper view, per second of board time.
    :param trail_s: length of the trail of past estimates, s.
    :param los_length: drawn length of each line of sight, mm.
    :param derive: which events to derive from the data (see :data:`ALL_DERIVED`).
    """

    def __init__(self, rec: rr.RecordingStream, arr: SensorArray, *, prefix: str = "",
                 geometry_rate_hz: float = 30.0, trail_s: float = 1.5, los_length: float = 160.0,
                 derive: frozenset[str] = frozenset({"gain", "gated"})) -> None:
        self.rec = rec
        self.arr = arr
        self.prefix = prefix.rstrip("/")
        self.los_length = los_length
        self.derive = derive
        self._geom_period_us = max(1, round(1e6 / geometry_rate_hz))
        self._trail_us = int(trail_s * 1e6)
        self._trail: collections.deque[tuple[int, float, float]] = collections.deque()
        self._last_geom_k: int | None = None
        self._last_truth_k: int | None = None
        self._last_truth_series_k: int | None = None
        self._mag_k = 1
        self._placed: set[str] = set()
        self._prev_gain: IntArray | None = None
        self._prev_gated: NDArray[np.bool_] | None = None
        self._prev_oom: NDArray[np.bool_] | None = None
        self._prev_health: int | None = None
        self.last_t_us: int | None = None
        # chi2 95 % bound of the NIS for k = 0..m used sensors (k = 0: no bound).
        self._chi2 = np.r_[np.nan, chdtri(np.arange(1, arr.m + 1), 0.05)]
        self.rows_written = 0

    def path(self, p: str) -> str:
        """``p`` (a :mod:`~psn_daemon.viz.style` path) under this device's subtree."""
        return self.prefix + p

    def _log(self, p: str, what: object, static: bool = False) -> None:
        self.rec.log(self.path(p), what, static=static)  # type: ignore[arg-type]

    def _send(self, p: str, tc: rr.TimeColumn, columns: object) -> None:
        self.rec.send_columns(self.path(p), indexes=[tc], columns=columns)  # type: ignore[arg-type]

    def _scalars(self, p: str, tc: rr.TimeColumn, values: object) -> None:
        self._send(p, tc, rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64)))

    # -- static --------------------------------------------------------------------------------

    def log_static(self, *, with_truth: bool = True) -> None:
        """Series styles and the fixed geometry (palm, sensors, lines of sight)."""
        arr = self.arr
        names = list(arr.names)
        lg = self._log
        # G has +y out of the palm; a 2-D view draws +y down, so G is flipped once here.
        lg(style.FRAME_G, rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
        lg(style.PALM, rr.LineStrips2D([geometry.palm_outline(arr)], colors=[style.PALM_RGB],
                                       radii=0.6, labels=["palm"], show_labels=False), static=True)
        lg(style.SENSORS, rr.Points2D(np.column_stack([arr.sx, arr.sy]), radii=2.0,
                                      colors=[style.SENSOR_RGB], labels=names,
                                      show_labels=True), static=True)
        lg(style.SENSOR_FACES, rr.LineStrips2D(geometry.face_segments(arr), radii=1.2,
                                               colors=[style.SENSOR_RGB]), static=True)
        lg(style.SENSOR_LOS, rr.LineStrips2D(geometry.los_segments(arr, self.los_length),
                                             radii=0.35, colors=[style.LOS_RGBA]), static=True)
        for n in STATE_NAMES:
            lg(style.state_path(n), rr.SeriesLines(
                names=[n, "+2σ", "−2σ"], colors=[style.EST_RGB, style.EST_BAND_RGB, style.EST_BAND_RGB],
                widths=[2.0, 1.0, 1.0]), static=True)
            if with_truth:
                lg(style.truth_path(n), rr.SeriesLines(names=["truth"], colors=[style.TRUTH_RGB],
                                                       widths=[1.5]), static=True)
        for i, n in enumerate(names):
            lg(style.sensor_path(n), rr.SeriesLines(
                names=[f"{n} y", f"{n} h(x̂)"], colors=[style.sensor_colour(i), style.H_PRED_RGB],
                widths=[1.5, 1.5]), static=True)
        palette = [style.sensor_colour(i) for i in range(arr.m)]
        lg(style.COUNTS, rr.SeriesLines(names=names, colors=palette), static=True)
        lg(style.GAIN, rr.SeriesLines(names=names, colors=palette, interpolation_mode="StepAfter"),
           static=True)
        lg(style.INNOVATION, rr.SeriesLines(names=names, colors=palette), static=True)
        lg(style.NIS, rr.SeriesLines(names=["NIS", "χ² 95 %"], colors=[style.EST_RGB, style.CHI2_RGB],
                                     widths=[1.5, 1.5]), static=True)
        lg(style.TRACE_P, rr.SeriesLines(names=["trace P"], colors=[style.EST_RGB]), static=True)
        lg(style.N_USED, rr.SeriesLines(names=["sensors used"], interpolation_mode="StepAfter"),
           static=True)
        lg(style.LOOP_US, rr.SeriesLines(names=["µs per frame in the daemon (max since the previous point)"],
                                         colors=[(120, 200, 255)]), static=True)
        lg(style.HEALTH, rr.SeriesLines(names=["health 0 OK 1 WARN 2 ERROR 3 STALE"],
                                        interpolation_mode="StepAfter"), static=True)
        lg(style.TRACK, rr.SeriesLines(names=[TRACK_LEGEND], colors=[style.TRACK_RGB],
                                       widths=[2.0], interpolation_mode="StepAfter"), static=True)

    # -- temporal ------------------------------------------------------------------------------

    def write(self, est: EstimateColumns | None, det: DetailColumns | None = None) -> None:
        """Log N estimates and M step details (each at its own board time; either may be
        None or empty): one send_columns per entity."""
        if det is not None and len(det):
            # The per-sensor plots at the steps with detail (detail_rate_hz + notable steps).
            td = _tc(det.t_us)
            for i, name in enumerate(self.arr.names):
                self._scalars(style.sensor_path(name), td,
                              np.column_stack([det.signal[:, i], det.h_pred[:, i]]))
            self._scalars(style.COUNTS, td, det.counts)
            self._scalars(style.GAIN, td, det.gain_idx)
            self._scalars(style.INNOVATION, td, det.innovation)
            self._scalars(style.LOOP_US, td, det.loop_us)   # the longest step since the previous detail
            self._derive_detail_events(det)
        if est is None or len(est) == 0:
            return
        n = len(est)
        tc = _tc(est.t_us)
        x, P = est.x, est.P
        sig2 = 2.0 * np.sqrt(np.clip(np.diagonal(P, axis1=1, axis2=2), 0.0, None))  # (N, 5)
        for j, name in enumerate(STATE_NAMES):
            self._scalars(style.state_path(name), tc,
                          np.column_stack([x[:, j], x[:, j] + sig2[:, j], x[:, j] - sig2[:, j]]))
        k = np.clip(est.n_used, 0, self.arr.m)
        self._scalars(style.NIS, tc, np.column_stack([est.nis, self._chi2[k]]))
        self._scalars(style.TRACE_P, tc, np.trace(P, axis1=1, axis2=2))
        self._scalars(style.N_USED, tc, est.n_used)
        self._scalars(style.HEALTH, tc, est.health)
        if est.track is not None:
            self._scalars(style.TRACK, tc, est.track)
        self._derive_events(est)
        self._write_geometry(est)
        self.last_t_us = int(est.t_us[-1])
        self.rows_written += n

    def write_signals(self, t_us: IntArray, y: FloatArray, h_pred: FloatArray) -> None:
        """Signals and predictions only (offline runs have no raw counts): (N,) µs, (N, m) mV.
        Also logs the innovations y − h."""
        if len(t_us) == 0:
            return
        tc = _tc(t_us)
        for i, name in enumerate(self.arr.names):
            self._scalars(style.sensor_path(name), tc, np.column_stack([y[:, i], h_pred[:, i]]))
        self._scalars(style.INNOVATION, tc, y - h_pred)

    def write_truth(self, t_us: IntArray, x_true: FloatArray) -> None:
        """Simulator truth: (N,) board µs and (N, 5) states, plotted beside each state and drawn
        as a green cylinder in the gripper view."""
        if len(t_us) == 0:
            return
        t_us = np.asarray(t_us, dtype=np.int64)
        x_true = np.asarray(x_true, dtype=np.float64)
        # Truth is smooth: plotted at TRUTH_RATE_HZ at most.
        keep = self._decimate(t_us // TRUTH_PERIOD_US, "_last_truth_series_k")
        if len(keep):
            tc = _tc(t_us[keep])
            for j, name in enumerate(STATE_NAMES):
                self._scalars(style.truth_path(name), tc, x_true[keep, j])
        idx = self._decimate(t_us // self._geom_period_us, "_last_truth_k")
        if len(idx):
            self._place(style.TRUTH, style.TRUTH_OUTLINE, style.TRUTH_CENTRE, style.TRUTH_RGB, 0.45,
                        35.0)   # thin, over the estimate's outline, so both stay visible
            xy = x_true[idx][:, [0, 2]]
            self._send(style.TRUTH, _tc(t_us[idx]), rr.Transform3D.columns(
                translation=np.column_stack([xy, np.zeros(len(xy))])))

    def write_events(self, t_us: list[int], levels: list[str], texts: list[str]) -> None:
        """Text-log events at board times (µs), one send_columns."""
        if not t_us:
            return
        self._send(style.EVENTS, _tc(np.asarray(t_us, dtype=np.int64)),
                   rr.TextLog.columns(text=texts, level=levels))

    # -- helpers -------------------------------------------------------------------------------

    def _set_time(self, t_us: int) -> None:
        self.rec.set_time(style.TIMELINE, duration=np.timedelta64(int(t_us), "us"))

    def _decimate(self, kk: IntArray, attr: str) -> NDArray[np.intp]:
        """Indices where the period index ``kk`` changes (the first sample of each)."""
        last = getattr(self, attr)
        prev = np.r_[kk[0] - 1 if last is None else last, kk[:-1]]
        setattr(self, attr, int(kk[-1]))
        return np.flatnonzero(kk != prev)

    def _place(self, path: str, outline: str, centre: str, rgb: tuple[int, int, int], radius: float,
               draw_order: float) -> None:
        """The static outline (radius r) and centre of a cylinder placed by ``path``'s transform;
        logged at first use, so nothing is drawn before the first estimate (or ever, for truth
        without a simulator)."""
        if path in self._placed:
            return
        self._placed.add(path)
        self._log(outline, rr.LineStrips2D([geometry.circle_strip(np.zeros(2), self.arr.radius)],
                                           colors=[rgb], radii=radius, draw_order=draw_order),
                  static=True)
        self._log(centre, rr.Points2D([[0.0, 0.0]], colors=[rgb], radii=max(1.2, 1.5 * radius),
                                      draw_order=draw_order + 10), static=True)
        if path == style.EST:
            unit = geometry.circle_strip(np.zeros(2), 1.0)
            # Widths in UI points (negative radii), so the ellipse's scale doesn't thicken them.
            self._log(style.EST_COV, rr.LineStrips2D([unit], colors=[style.COV_RGB], radii=-1.5,
                                                     draw_order=38.0), static=True)

    def _write_geometry(self, est: EstimateColumns) -> None:
        """The gripper view at ``geometry_rate_hz`` of board time: all of a batch's redraws of an
        entity in one ``send_columns`` (the instances of each redraw given by ``partition``)."""
        arr = self.arr
        kk = est.t_us // self._geom_period_us
        idx = self._decimate(kk, "_last_geom_k")
        if not len(idx):
            return
        self._place(style.EST, style.EST_OUTLINE, style.EST_CENTRE, style.EST_RGB, 1.0, 30.0)
        n = len(idx)
        t = est.t_us[idx]
        centres = est.x[idx][:, [0, 2]]
        mats = np.empty((n, 3, 3))
        mag_rows: list[int] = []
        mag_mats: list[FloatArray] = []
        strips: list[FloatArray] = [np.zeros((0, 2, 2))]   # per redraw, (k, 2, 2) segments
        strip_alpha: list[NDArray[np.uint8]] = [np.zeros(0, dtype=np.uint8)]
        n_strips = np.zeros(n, dtype=np.int64)
        hits_all: list[FloatArray] = [np.zeros((0, 2))]
        n_hits = np.zeros(n, dtype=np.int64)
        for r, i in enumerate(idx):
            ti = int(est.t_us[i])
            cx, cy = float(centres[r, 0]), float(centres[r, 1])
            if est.flags[i] & EstimateFlag.REINIT:
                self._trail.clear()             # don't draw a line across a re-initialisation
            self._trail.append((ti, cx, cy))
            while self._trail and self._trail[0][0] < ti - self._trail_us:
                self._trail.popleft()
            L = geometry.cov_ellipse_matrix(est.P[i][np.ix_([0, 2], [0, 2])])
            mats[r] = _mat3(L)
            # A well-converged 2σ ellipse is a fraction of a mm: invisible at the scale of the
            # gripper. Then also draw it magnified (1-2-5 steps), and say so in its label.
            k = geometry.magnification_of_matrix(L, MIN_VISIBLE_MM)
            if k != self._mag_k:                # rare: the label (or the clear) at this time
                self._set_time(ti)
                if k > 1:
                    self._log(style.EST_COV_MAG, rr.LineStrips2D(
                        [geometry.circle_strip(np.zeros(2), 1.0)], colors=[style.COV_RGB], radii=-1.0,
                        draw_order=37.0, labels=[f"2σ ×{k}"], show_labels=True))
                else:
                    self._log(style.EST_COV_MAG, rr.Clear(recursive=False))
                self._mag_k = k
            if k > 1:
                mag_rows.append(r)
                mag_mats.append(_mat3(k * L))
            seg, alpha = geometry.trail_segments(np.array([(p[1], p[2]) for p in self._trail]))
            strips.append(seg)
            strip_alpha.append(alpha)
            n_strips[r] = len(seg)
            hits, ok = geometry.los_hits(arr, centres[r])
            hits_all.append(hits[ok])
            n_hits[r] = int(ok.sum())
        tc = _tc(t)
        self._send(style.EST, tc, rr.Transform3D.columns(
            translation=np.column_stack([centres, np.zeros(n)])))
        self._send(style.EST_COV, tc, rr.Transform3D.columns(mat3x3=mats))
        segs = np.concatenate(strips)            # (S, 2, 2)
        self._send(style.EST_TRAIL, tc, rr.LineStrips2D.columns(
            strips=list(segs), colors=_rgba(style.EST_RGB, np.concatenate(strip_alpha)),
            radii=np.full(len(segs), 0.5)).partition(n_strips))
        pts = np.concatenate(hits_all)
        self._send(style.SENSOR_HITS, tc, rr.Points2D.columns(
            positions=pts, colors=np.tile(np.array(style.SENSOR_RGB, dtype=np.uint8), (len(pts), 1)),
            radii=np.full(len(pts), 1.2)).partition(n_hits))
        if mag_rows:
            self._send(style.EST_COV_MAG, _tc(t[mag_rows]),
                       rr.Transform3D.columns(mat3x3=np.stack(mag_mats)))
        if est.object_class is not None and est.size is not None:
            shapes = [geometry.recognised_outline(int(est.object_class[i]), est.x[i],
                                                  float(est.size[i])) for i in idx]
            self._send(style.EST_SHAPE, tc, rr.LineStrips2D.columns(
                strips=[s for s in shapes if len(s)],
                colors=np.tile(np.array(style.EST_RGB, dtype=np.uint8),
                               (sum(1 for s in shapes if len(s)), 1)),
                radii=np.full(sum(1 for s in shapes if len(s)), 0.8)).partition(
                    np.array([1 if len(s) else 0 for s in shapes], dtype=np.int64)))

    def _add_events(self, kind: str, rows: list[tuple[int, str, str]]) -> None:
        """Log derived events: at most :data:`MAX_EVENTS_PER_BATCH` of a kind, the rest in one
        summary line."""
        ts = [t for t, _, _ in rows[:MAX_EVENTS_PER_BATCH]]
        lv = [level for _, level, _ in rows[:MAX_EVENTS_PER_BATCH]]
        tx = [text for _, _, text in rows[:MAX_EVENTS_PER_BATCH]]
        if len(rows) > MAX_EVENTS_PER_BATCH:
            ts.append(rows[-1][0])
            lv.append("DEBUG")
            tx.append(f"... and {len(rows) - MAX_EVENTS_PER_BATCH} more {kind} events")
        self.write_events(ts, lv, tx)

    def _derive_detail_events(self, det: DetailColumns) -> None:
        """Gain switches and gating / out-of-model edges, from the step details."""
        names = self.arr.names
        tf = det.t_us
        if "gain" in self.derive:
            g = det.gain_idx
            prev = np.vstack([g[:1] if self._prev_gain is None else self._prev_gain[None], g[:-1]])
            rows = []
            changed = g != prev
            for i in np.flatnonzero(changed.any(axis=1)):   # one line per sample
                sw = ", ".join(f"{names[s]} {prev[i, s]} → {g[i, s]}" for s in np.flatnonzero(changed[i]))
                rows.append((int(tf[i]), "INFO", f"gain switch {sw}"))
            self._add_events("gain", rows)
            self._prev_gain = g[-1].copy()
        if "gated" in self.derive:
            for mask, attr, what in ((det.gated, "_prev_gated", "gated out (Mahalanobis gate)"),
                                     (det.out_of_model, "_prev_oom", "out of the model's domain")):
                last = getattr(self, attr)
                prev = np.vstack([np.zeros_like(mask[:1]) if last is None else last[None], mask[:-1]])
                rows = [(int(tf[i]), "WARN", f"{names[s]} {what}")
                        for i, s in zip(*np.nonzero(mask & ~prev), strict=True)]
                self._add_events(what.split()[0], rows)
                setattr(self, attr, mask[-1].copy())

    def _derive_events(self, est: EstimateColumns) -> None:
        """Re-initialisations and health changes, from the estimates' flags."""
        if "reinit" in self.derive:
            rows = [(int(est.t_us[i]), "INFO", "filter initialised") if self.rows_written == 0 and i == 0
                    else (int(est.t_us[i]), "WARN", "filter re-initialised")
                    for i in np.flatnonzero(est.flags & EstimateFlag.REINIT)]
            self._add_events("re-init", rows)
        if "health" in self.derive:
            h = est.health
            prev = np.r_[h[0] if self._prev_health is None else self._prev_health, h[:-1]]
            rows = []
            for i in np.flatnonzero(h != prev):
                level = "INFO" if h[i] == Health.OK else ("WARN" if h[i] == Health.WARN else "ERROR")
                rows.append((int(est.t_us[i]), level,
                             f"health {Health(int(prev[i])).name} → {Health(int(h[i])).name}"))
            self._add_events("health", rows)
            self._prev_health = int(h[-1])
