"""The paper's Fig. 2 for each fitted sensor: the fit error of eq. (1) (data - model, mV)
projected onto the error-theta plane (top, theta in degrees) and the error-d plane (bottom,
d in mm), as a PNG (matplotlib, Agg backend) and as a rerun recording.

Points are coloured by region: the calibrated region (``|theta| <= theta_max``, ``d >= d_min``),
beyond the angle limit, and below the distance limit, where the paper found the model's
systematic errors (65° and 10 mm).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from psn_daemon.calibration.fit import CalibrationResult, SensorFit
from psn_daemon.errors import CalibrationError

_COLOURS = {"calibrated": (31, 119, 180), "beyond_angle": (214, 39, 40),
            "below_distance": (255, 127, 14)}


def region_masks(f: SensorFit, theta_max_deg: float, d_min_mm: float
                 ) -> dict[str, NDArray[np.bool_]]:
    """Masks over ``f``'s screened points (with a residual) for each plotted region; a point
    both beyond the angle and below the distance limit is counted as below the distance."""
    ok = np.isfinite(f.residual)
    below = ok & (f.d < d_min_mm)
    beyond = ok & ~below & (np.abs(f.theta) > math.radians(theta_max_deg))
    return {"calibrated": ok & ~below & ~beyond, "beyond_angle": beyond, "below_distance": below}


def write_fig2_pngs(result: CalibrationResult, out_dir: str | Path) -> list[Path]:
    """One PNG per sensor, ``<out_dir>/<sensor>_fit_error.png``. Returns the paths written."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    o = result.options
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CalibrationError(f"cannot create plot folder {out}: {exc.strerror or exc}") from exc
    paths = []
    for f in result.fits:
        masks = region_masks(f, o.theta_max_deg, o.d_min_mm)
        cal = f.stats["calibrated"]
        # Linear within the decade above the calibrated region's rms, logarithmic beyond (the
        # errors below 10 mm are thousands of mV); a decade threshold keeps the labels apart.
        rms = cal.rms_mv if math.isfinite(cal.rms_mv) else 1.0
        lin = 10.0 ** math.ceil(math.log10(max(rms, 1.0)))
        fig, (ax_t, ax_d) = plt.subplots(2, 1, figsize=(8, 7), constrained_layout=True)
        for region, m in masks.items():
            c = tuple(v / 255 for v in _COLOURS[region])
            label = {"calibrated": "calibrated region",
                     "beyond_angle": f"|theta| > {o.theta_max_deg:g} deg",
                     "below_distance": f"d < {o.d_min_mm:g} mm"}[region]
            ax_t.scatter(np.degrees(f.theta[m]), f.residual[m], s=2, color=c, label=label,
                         rasterized=True)
            ax_d.scatter(f.d[m], f.residual[m], s=2, color=c, rasterized=True)
        for ax in (ax_t, ax_d):
            ax.set_yscale("symlog", linthresh=lin, linscale=1.5)
            ax.yaxis.set_minor_locator(matplotlib.ticker.NullLocator())
            ax.axhline(0.0, color="k", lw=0.5)
            ax.set_ylabel("error, data - model (mV)")
            ax.grid(True, alpha=0.3)
        for x in (-o.theta_max_deg, o.theta_max_deg):
            ax_t.axvline(x, color="grey", ls="--", lw=0.8)
        ax_d.axvline(o.d_min_mm, color="grey", ls="--", lw=0.8)
        ax_t.set_xlabel("theta (deg)")
        ax_d.set_xlabel("d (mm)")
        ax_t.legend(loc="best", markerscale=4, fontsize=8)
        b = f.beta
        ax_t.set_title(
            f"{f.name}: eq. (1) fit error (Fig. 2)  beta = ({b[0]:.4g}, {b[1]:.4g}, {b[2]:.4g}, "
            f"{b[3]:.4g} mm)\ncalibrated rms {cal.rms_mv:.3g} mV (n={cal.n}); beyond "
            f"{f.stats['beyond_angle'].rms_mv:.3g} mV; below {f.stats['below_distance'].rms_mv:.3g} mV",
            fontsize=9)
        p = out / f"{f.name}_fit_error.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    return paths


def log_fig2_rerun(result: CalibrationResult, rrd_path: str | Path,
                   recording_id: str | None = None) -> Path:
    """Log every sensor's Fig. 2 projections to a rerun file (rerun-sdk 0.41), as static data:

    - ``calibration/<sensor>/error_vs_theta/<region>``: Points2D at (theta deg, error mV);
    - ``calibration/<sensor>/error_vs_d/<region>``: Points2D at (d mm, error mV);
    - ``calibration/<sensor>/summary``: a TextDocument with beta, stderr and the statistics.
    """
    import rerun as rr

    o = result.options
    p = Path(rrd_path)
    p.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("psn-calibrate", recording_id=recording_id)
    rec.save(str(p))
    try:
        for f in result.fits:
            base = f"calibration/{f.name}"
            for region, m in region_masks(f, o.theta_max_deg, o.d_min_mm).items():
                err = f.residual[m]
                colour = _COLOURS[region]
                rec.log(f"{base}/error_vs_theta/{region}",
                        rr.Points2D(np.column_stack([np.degrees(f.theta[m]), err]),
                                    colors=colour, radii=0.3), static=True)
                rec.log(f"{base}/error_vs_d/{region}",
                        rr.Points2D(np.column_stack([f.d[m], err]), colors=colour, radii=0.3),
                        static=True)
            rec.log(f"{base}/summary", rr.TextDocument(_summary_md(f), media_type="text/markdown"),
                    static=True)
    finally:
        rec.disconnect()     # writes the file's footer
    return p


def _summary_md(f: SensorFit) -> str:
    rows = "\n".join(f"| {k} | {v:.6g} | {e:.3g} |" for k, v, e in
                     zip(("beta1", "beta2", "beta3", "beta4"), f.beta, f.stderr, strict=True))
    stats = "\n".join(f"| {k} | {s.n} | {s.rms_mv:.4g} | {s.mean_mv:.4g} | {s.max_abs_mv:.4g} |"
                      for k, s in f.stats.items())
    return (f"# {f.name}\n\n| param | value | stderr |\n|---|---|---|\n{rows}\n\n"
            f"| region | n | rms mV | mean mV | max abs mV |\n|---|---|---|---|---|\n{stats}\n")
