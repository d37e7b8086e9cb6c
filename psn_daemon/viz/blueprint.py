"""The default rerun blueprint of psn: the gripper view large on the left, events under it;
states, sensor signals and filter health (the track state first) on the right. Sent from code
with every recording; with several devices in one recording, one tab per device, each showing
its own entity subtree (``/<device>/...``)."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import rerun as rr
import rerun.blueprint as rrb
import rerun.blueprint.encodings as rrbe
from scipy.special import chdtri

from psn_daemon.viz import style
from psn_daemon.viz.batch import ViewScales

log = logging.getLogger(__name__)

#: Plot titles with units, per state.
STATE_TITLES: dict[str, str] = {
    "q1": "q1 (mm)", "q2": "q2 (mm)", "q1_dot": "q1 rate (mm/s)", "q2_dot": "q2 rate (mm/s)",
    "lambda": "λ reflectance",
}


def _window(seconds: float) -> rr.VisibleTimeRange:
    return rr.VisibleTimeRange(
        style.TIMELINE,
        start=rr.TimeRangeBoundary.cursor_relative(seconds=-seconds),
        end=rr.TimeRangeBoundary.cursor_relative())


@dataclass(frozen=True)
class DeviceView:
    """What one device's part of the layout needs.

    :param prefix: the device's entity subtree (``/<device>``; "" for none).
    :param sensor_names: the sensors, in the config's order.
    :param x_range: the gripper view's x bounds in G, mm.
    :param y_range: its y bounds in G, mm.
    :param scales: fixed plot ranges (None: the defaults).
    :param title: the tab's title when several devices share the viewer.
    """

    prefix: str
    sensor_names: tuple[str, ...]
    x_range: tuple[float, float]
    y_range: tuple[float, float]
    scales: ViewScales | None = None
    title: str = ""


def make_blueprint(devices: Sequence[DeviceView], *, plot_window_s: float = 10.0) -> rrb.Blueprint:
    """The default layout: one device's views, or a tab per device."""
    parts = [device_container(d, plot_window_s=plot_window_s) for d in devices]
    top = parts[0] if len(parts) == 1 else rrb.Tabs(*parts)
    return rrb.Blueprint(
        top,
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        # No play_state: the viewer follows a live stream and plays a file from its start
        # ("following" for a file makes `rerun --screenshot-to` shoot before the data loads).
        rrb.TimePanel(state="collapsed", timeline=style.TIMELINE),
        collapse_panels=False,
    )


def device_container(dev: DeviceView, *, plot_window_s: float = 10.0) -> rrb.Horizontal:
    """One device's views. ``dev.x_range``/``dev.y_range`` are the gripper view's bounds in G (mm).

    NIS, innovation and loop-time plots get fixed ranges (``scales``; NIS up to 3× its χ² 95 %
    bound for all sensors), so the filter's start-up transient doesn't flatten them."""
    sensor_names, x_range, y_range, scales = dev.sensor_names, dev.x_range, dev.y_range, dev.scales
    pre = dev.prefix.rstrip("/")
    win = [_window(plot_window_s)]
    sc = scales or ViewScales()
    nis_top = 3.0 * float(chdtri(max(1, len(sensor_names)), 0.05))

    def ts(name: str, origin: str, legend: bool = False, **kw: object) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(
            name=name, origin=pre + origin, time_ranges=win,
            plot_legend=rrb.PlotLegend(corner="LeftTop", visible=legend), **kw)  # type: ignore[arg-type]

    # The view's space is G with y negated (see style.FRAME_G), so its bounds are too.
    gripper = rrb.Spatial2DView(
        name="Gripper frame G (mm)", origin=pre + style.GRIPPER,
        visual_bounds=rrb.VisualBounds2D(x_range=x_range, y_range=(-y_range[1], -y_range[0])),
        background=(20, 20, 24))
    # The entity path is always <device>/events: show only time, level and text.
    events = rrb.TextLogView(
        name="Events", origin=pre + style.EVENTS,
        columns=rrb.archetypes.TextLogColumns(text_log_columns=[
            rrbe.TextLogColumn("EntityPath", visible=False), rrbe.TextLogColumn("LogLevel"),
            rrbe.TextLogColumn("Body")]))
    t = STATE_TITLES
    positions = rrb.Horizontal(ts(t["q1"], style.state_path("q1")), ts(t["q2"], style.state_path("q2")),
                               ts(t["lambda"], style.state_path("lambda")))
    rates = rrb.Horizontal(ts(t["q1_dot"], style.state_path("q1_dot")),
                           ts(t["q2_dot"], style.state_path("q2_dot")),
                           ts("trace P", style.TRACE_P))
    sensors = rrb.Horizontal(*[ts(f"{n} (mV)", style.sensor_path(n), legend=True) for n in sensor_names])
    health = rrb.Horizontal(
        ts("track state", style.TRACK, legend=True, axis_y=rrb.ScalarAxis(range=(-0.3, 3.3))),
        ts("NIS, χ² 95 %", style.NIS, legend=True, axis_y=rrb.ScalarAxis(range=(0.0, nis_top))),
        ts("innovation (mV)", style.INNOVATION,
           axis_y=rrb.ScalarAxis(range=(-sc.innovation_mv, sc.innovation_mv))),
        rrb.Tabs(ts("µs per frame", style.LOOP_US, axis_y=rrb.ScalarAxis(range=(0.0, sc.loop_max_us))),
                 ts("raw counts", style.COUNTS, legend=True),
                 ts("gain index", style.GAIN, legend=True), ts("sensors used", style.N_USED),
                 ts("health", style.HEALTH), name="health"))
    right = rrb.Vertical(positions, rates, sensors, health)
    left = rrb.Vertical(gripper, events, row_shares=[4, 1])
    return rrb.Horizontal(left, right, column_shares=[2, 3], name=dev.title or None)
