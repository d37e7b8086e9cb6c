"""Turn batches of estimates into rerun rows: the one logging code behind the live sink, replay
and the offline experiment writer.

Input is columnar (numpy arrays of N samples): a batch's entities go out in one
``send_record_batch`` per time index (:class:`~psn_daemon.viz.columns.EntityColumns`; rerun's
fixed per-call overhead dominates), one chunk per entity: the scalars of every estimate, those
of the rows with step detail, and the gripper view, which is redrawn at ``geometry_rate_hz`` of
*board* time, not per sample. All times are board time, µs,
stored on the ``board_time`` duration timeline (ns, exact). Lengths mm, signals mV; the state
is ``[q1, q1_dot, q2, q2_dot, lambda]`` in the gripper frame G.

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
from psn_daemon.viz.columns import EntityColumns

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Derived event kinds: gain switches and gating/out-of-model edges come from StepDetail; re-inits
#: and health changes from the estimates' flags (only when the daemon doesn't report them itself).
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


class RerunWriter:
    """Logs psn data into a :class:`rerun.RecordingStream` (which owns the sinks).

    :param rec: the recording stream.
    :param arr: the sensors (poses in G, radius) for the gripper view.
    :param geometry_rate_hz: redraw rate of the gripper view, per second of board time.
    :param trail_s: length of the trail of past estimates, s.
    :param los_length: drawn length of each line of sight, mm.
    :param derive: which events to derive from the data (see :data:`ALL_DERIVED`).
    """

    def __init__(self, rec: rr.RecordingStream, arr: SensorArray, *, geometry_rate_hz: float = 30.0,
                 trail_s: float = 1.5, los_length: float = 160.0,
                 derive: frozenset[str] = frozenset({"gain", "gated"})) -> None:
        self.rec = rec
        self.arr = arr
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

    # -- static --------------------------------------------------------------------------------

    def log_static(self, *, with_truth: bool = True) -> None:
        """Series styles and the fixed geometry (palm, sensors, lines of sight)."""
        rec, arr = self.rec, self.arr
        names = list(arr.names)
        # G has +y out of the palm; a 2-D view draws +y down, so G is flipped once here.
        rec.log(style.FRAME_G, rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
        rec.log(style.PALM, rr.LineStrips2D([geometry.palm_outline(arr)], colors=[style.PALM_RGB],
                                            radii=0.6, labels=["palm"], show_labels=False), static=True)
        rec.log(style.SENSORS, rr.Points2D(np.column_stack([arr.sx, arr.sy]), radii=2.0,
                                           colors=[style.SENSOR_RGB], labels=names,
                                           show_labels=True), static=True)
        rec.log(style.SENSOR_FACES, rr.LineStrips2D(geometry.face_segments(arr), radii=1.2,
                                                    colors=[style.SENSOR_RGB]), static=True)
        rec.log(style.SENSOR_LOS, rr.LineStrips2D(geometry.los_segments(arr, self.los_length),
                                                  radii=0.35, colors=[style.LOS_RGBA]), static=True)
        for n in STATE_NAMES:
            rec.log(style.state_path(n), rr.SeriesLines(
                names=[n, "+2σ", "−2σ"], colors=[style.EST_RGB, style.EST_BAND_RGB, style.EST_BAND_RGB],
                widths=[2.0, 1.0, 1.0]), static=True)
            if with_truth:
                rec.log(style.truth_path(n), rr.SeriesLines(names=["truth"], colors=[style.TRUTH_RGB],
                                                            widths=[1.5]), static=True)
        for i, n in enumerate(names):
            rec.log(style.sensor_path(n), rr.SeriesLines(
                names=[f"{n} y", f"{n} h(x̂)"], colors=[style.sensor_colour(i), style.H_PRED_RGB],
                widths=[1.5, 1.5]), static=True)
        palette = [style.sensor_colour(i) for i in range(arr.m)]
        rec.log(style.COUNTS, rr.SeriesLines(names=names, colors=palette), static=True)
        rec.log(style.GAIN, rr.SeriesLines(names=names, colors=palette, interpolation_mode="StepAfter"),
                static=True)
        rec.log(style.INNOVATION, rr.SeriesLines(names=names, colors=palette), static=True)
        rec.log(style.NIS, rr.SeriesLines(names=["NIS", "χ² 95 %"], colors=[style.EST_RGB, style.CHI2_RGB],
                                          widths=[1.5, 1.5]), static=True)
        rec.log(style.TRACE_P, rr.SeriesLines(names=["trace P"], colors=[style.EST_RGB]), static=True)
        rec.log(style.N_USED, rr.SeriesLines(names=["sensors used"], interpolation_mode="StepAfter"),
                static=True)
        rec.log(style.LOOP_US,
                rr.SeriesLines(names=["µs per frame in the daemon (max since the previous point)"],
                               colors=[(120, 200, 255)]), static=True)
        rec.log(style.HEALTH, rr.SeriesLines(names=["health 0 OK 1 WARN 2 ERROR 3 STALE"],
                                             interpolation_mode="StepAfter"), static=True)
        rec.log(style.TRACK, rr.SeriesLines(names=[TRACK_LEGEND], colors=[style.TRACK_RGB],
                                            widths=[2.0], interpolation_mode="StepAfter"),
                static=True)

    # -- temporal ------------------------------------------------------------------------------

    def write(self, est: EstimateColumns, det: DetailColumns | None = None) -> None:
        """Log N estimates (and their step details) in one send_columns per entity."""
        n = len(est)
        if n == 0:
            return
        rec = self.rec
        cols = EntityColumns(style.TIMELINE)
        x, P = est.x, est.P
        sig2 = 2.0 * np.sqrt(np.clip(np.diagonal(P, axis1=1, axis2=2), 0.0, None))  # (N, 5)
        for j, name in enumerate(STATE_NAMES):
            cols.scalars(style.state_path(name),
                     np.column_stack([x[:, j], x[:, j] + sig2[:, j], x[:, j] - sig2[:, j]]))
        k = np.clip(est.n_used, 0, self.arr.m)
        cols.scalars(style.NIS, np.column_stack([est.nis, self._chi2[k]]))
        cols.scalars(style.TRACE_P, np.trace(P, axis1=1, axis2=2))
        cols.scalars(style.N_USED, est.n_used)
        cols.scalars(style.HEALTH, est.health)
        if est.track is not None:
            cols.scalars(style.TRACK, est.track)
        cols.send(rec, est.t_us)
        if det is not None and det.full.any():
            # The per-sensor plots at the rows with full detail (detail_rate_hz + notable steps).
            f = det.full
            sc = EntityColumns(style.TIMELINE)
            for i, name in enumerate(self.arr.names):
                sc.scalars(style.sensor_path(name), np.column_stack([det.signal[f, i], det.h_pred[f, i]]))
            sc.scalars(style.COUNTS, det.counts[f])
            sc.scalars(style.GAIN, det.gain_idx[f])
            sc.scalars(style.INNOVATION, det.innovation[f])
            sc.scalars(style.LOOP_US, det.loop_us[f])   # the longest step since the previous detail
            sc.send(rec, est.t_us[f])
        self._derive_events(est, det)
        self._write_geometry(est)
        self.last_t_us = int(est.t_us[-1])
        self.rows_written += n

    def write_signals(self, t_us: IntArray, y: FloatArray, h_pred: FloatArray) -> None:
        """Signals and predictions only (offline runs have no raw counts): (N,) µs, (N, m) mV.
        Also logs the innovations y − h."""
        if len(t_us) == 0:
            return
        cols = EntityColumns(style.TIMELINE)
        for i, name in enumerate(self.arr.names):
            cols.scalars(style.sensor_path(name), np.column_stack([y[:, i], h_pred[:, i]]))
        cols.scalars(style.INNOVATION, y - h_pred)
        cols.send(self.rec, t_us)

    def write_truth(self, t_us: IntArray, x_true: FloatArray) -> None:
        """Simulator truth: (N,) board µs and (N, 5) states, plotted beside each state and drawn
        as a green cylinder in the gripper view."""
        if len(t_us) == 0:
            return
        t_us = np.asarray(t_us, dtype=np.int64)
        # Truth is smooth: plotted at TRUTH_RATE_HZ at most (5 entities per batch saved for 4/5).
        keep = self._decimate(t_us // TRUTH_PERIOD_US, "_last_truth_series_k")
        if len(keep):
            cols = EntityColumns(style.TIMELINE)
            for j, name in enumerate(STATE_NAMES):
                cols.scalars(style.truth_path(name), x_true[keep, j])
            cols.send(self.rec, t_us[keep])
        kk = t_us // self._geom_period_us
        idx = self._decimate(kk, "_last_truth_k")
        if len(idx):
            self._place(style.TRUTH, style.TRUTH_OUTLINE, style.TRUTH_CENTRE, style.TRUTH_RGB, 0.45,
                        35.0)   # thin, over the estimate's outline, so both stay visible
            tc = EntityColumns(style.TIMELINE)
            tc.translations(style.TRUTH, x_true[idx][:, [0, 2]])
            tc.send(self.rec, t_us[idx])

    def write_events(self, t_us: list[int], levels: list[str], texts: list[str]) -> None:
        """Text-log events at board times (µs), one send_columns."""
        if not t_us:
            return
        self.rec.send_columns(style.EVENTS, indexes=[_tc(np.asarray(t_us, dtype=np.int64))],
                              columns=rr.TextLog.columns(text=texts, level=levels))

    # -- helpers -------------------------------------------------------------------------------

    def _set_time(self, t_us: int) -> None:
        self.rec.set_time(style.TIMELINE, duration=np.timedelta64(int(t_us), "us"))

    def _decimate(self, kk: IntArray, attr: str) -> NDArray[np.intp]:
        """Indices where the geometry period index ``kk`` changes (the first sample of each)."""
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
        self.rec.log(outline, rr.LineStrips2D([geometry.circle_strip(np.zeros(2), self.arr.radius)],
                                              colors=[rgb], radii=radius, draw_order=draw_order),
                     static=True)
        self.rec.log(centre, rr.Points2D([[0.0, 0.0]], colors=[rgb], radii=max(1.2, 1.5 * radius),
                                         draw_order=draw_order + 10), static=True)
        if path == style.EST:
            unit = geometry.circle_strip(np.zeros(2), 1.0)
            # Widths in UI points (negative radii), so the ellipse's scale doesn't thicken them.
            self.rec.log(style.EST_COV, rr.LineStrips2D([unit], colors=[style.COV_RGB], radii=-1.5,
                                                        draw_order=38.0), static=True)

    def _write_geometry(self, est: EstimateColumns) -> None:
        """The gripper view at ``geometry_rate_hz`` of board time: all of a batch's redraws, of
        every entity, in one ``send_record_batch`` (a ``log`` per entity and redraw costs
        several times the CPU of a ``send_columns`` per entity, and that more than this, in the
        logger process, which competes with the loop)."""
        rec, arr = self.rec, self.arr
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
        strips: list[FloatArray] = []           # per redraw, (k, 2, 2) segments
        strip_alpha: list[NDArray[np.uint8]] = []
        n_strips = np.zeros(n, dtype=np.int64)
        hits_all: list[FloatArray] = []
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
                    rec.log(style.EST_COV_MAG, rr.LineStrips2D(
                        [geometry.circle_strip(np.zeros(2), 1.0)], colors=[style.COV_RGB], radii=-1.0,
                        draw_order=37.0, labels=[f"2σ ×{k}"], show_labels=True))
                else:
                    rec.log(style.EST_COV_MAG, rr.Clear(recursive=False))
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
        g = EntityColumns(style.TIMELINE)         # the whole view in one call
        g.translations(style.EST, centres)
        g.mat3x3(style.EST_COV, mats)
        alpha_all = np.concatenate(strip_alpha)
        ns = len(alpha_all)
        segs = np.concatenate(strips)            # (S, 2, 2)
        g.segments(style.EST_TRAIL, segs, n_strips)
        g.colors(style.EST_TRAIL, "LineStrips2D",
                 np.column_stack([np.tile(style.EST_RGB, (ns, 1)), alpha_all]), n_strips)
        g.radii(style.EST_TRAIL, "LineStrips2D", np.full(ns, 0.5), n_strips)
        pts = np.concatenate(hits_all) if hits_all else np.zeros((0, 2))
        g.points(style.SENSOR_HITS, pts, n_hits)
        g.colors(style.SENSOR_HITS, "Points2D", np.tile(style.SENSOR_RGB, (len(pts), 1)), n_hits)
        g.radii(style.SENSOR_HITS, "Points2D", np.full(len(pts), 1.2), n_hits)
        g.send(rec, t)
        if mag_rows:
            mg = EntityColumns(style.TIMELINE)
            mg.mat3x3(style.EST_COV_MAG, np.stack(mag_mats))
            mg.send(rec, t[mag_rows])

    def _derive_events(self, est: EstimateColumns, det: DetailColumns | None) -> None:
        ts: list[int] = []
        lv: list[str] = []
        tx: list[str] = []
        names = self.arr.names

        def add(kind: str, rows: list[tuple[int, str, str]]) -> None:
            for t, level, text in rows[:MAX_EVENTS_PER_BATCH]:
                ts.append(t)
                lv.append(level)
                tx.append(text)
            if len(rows) > MAX_EVENTS_PER_BATCH:
                ts.append(rows[-1][0])
                lv.append("DEBUG")
                tx.append(f"... and {len(rows) - MAX_EVENTS_PER_BATCH} more {kind} events")

        tf = est.t_us if det is None else est.t_us[det.full]     # the rows with full detail
        if det is not None and "gain" in self.derive and det.full.any():
            g = det.gain_idx[det.full]
            prev = np.vstack([g[:1] if self._prev_gain is None else self._prev_gain[None], g[:-1]])
            rows = []
            changed = g != prev
            for i in np.flatnonzero(changed.any(axis=1)):   # one line per sample
                sw = ", ".join(f"{names[s]} {prev[i, s]} → {g[i, s]}" for s in np.flatnonzero(changed[i]))
                rows.append((int(tf[i]), "INFO", f"gain switch {sw}"))
            add("gain", rows)
            self._prev_gain = g[-1].copy()
        if det is not None and "gated" in self.derive and det.full.any():
            for mask, attr, what in ((det.gated[det.full], "_prev_gated", "gated out (Mahalanobis gate)"),
                                     (det.out_of_model[det.full], "_prev_oom", "out of the model's domain")):
                last = getattr(self, attr)
                prev = np.vstack([np.zeros_like(mask[:1]) if last is None else last[None], mask[:-1]])
                rows = [(int(tf[i]), "WARN", f"{names[s]} {what}")
                        for i, s in zip(*np.nonzero(mask & ~prev), strict=True)]
                add(what.split()[0], rows)
                setattr(self, attr, mask[-1].copy())
        if "reinit" in self.derive:
            rows = [(int(est.t_us[i]), "INFO", "filter initialised") if self.rows_written == 0 and i == 0
                    else (int(est.t_us[i]), "WARN", "filter re-initialised")
                    for i in np.flatnonzero(est.flags & EstimateFlag.REINIT)]
            add("re-init", rows)
        if "health" in self.derive:
            h = est.health
            prev = np.r_[h[0] if self._prev_health is None else self._prev_health, h[:-1]]
            rows = []
            for i in np.flatnonzero(h != prev):
                level = "INFO" if h[i] == Health.OK else ("WARN" if h[i] == Health.WARN else "ERROR")
                rows.append((int(est.t_us[i]), level,
                             f"health {Health(int(prev[i])).name} → {Health(int(h[i])).name}"))
            add("health", rows)
            self._prev_health = int(h[-1])
        self.write_events(ts, lv, tx)
