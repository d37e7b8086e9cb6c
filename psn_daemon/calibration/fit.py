"""Per-sensor fit of eq. (1) to a calibration sweep, as in the paper's Sec. 2.2.

For each sensor the cylinder centres ``(u, w)`` (mm, sensor frame) are turned into angle and
distance by eq. (2),

    theta = asin(u / r),    d = w - r cos(theta),                                         (2)

the points the model cannot describe are screened out and counted (non-finite, saturated,
``|u| >= r`` as in the paper, and ``d <= 0``: the surface at or behind the sensor's face), and

    h = lambda * beta1 / (d + beta4)**beta2 * cos(beta3 * theta)                          (1)

is fitted with ``lambda`` = 1 (white paper, the paper's convention) by
:func:`scipy.optimize.least_squares` (trust-region reflective, bounded), with the analytic
Jacobian of :func:`~psn_daemon.model.sensor.sensor_response_partials`. The fit runs in
``p = (ln beta1, beta2, beta3, beta4)``: beta1 spans orders of magnitude and is strongly
correlated with beta2 and beta4, so its logarithm keeps the problem well scaled. The starting
point comes from log-linear fits of ``ln h - ln cos(beta3 theta) = ln beta1 - beta2 ln(d + beta4)``
on a grid of (beta3, beta4), keeping the best in mV.

Units: u, w, d, beta4 in mm; theta rad; signals and residuals in mV; beta1 in mV·mm^beta2.
Residuals are ``data - model`` (mV), the error of the paper's Fig. 2.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import OptimizeResult, least_squares

from psn_daemon.calibration.sweep import SensorSweep, Sweep
from psn_daemon.errors import CalibrationError
from psn_daemon.model.geometry import theta_d
from psn_daemon.model.sensor import sensor_response, sensor_response_partials

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
Loss = Literal["linear", "soft_l1", "huber"]
LOSSES: tuple[str, ...] = ("soft_l1", "huber", "linear")
PARAM_NAMES = ("beta1", "beta2", "beta3", "beta4")

#: Bounds of (beta2, beta3) and of beta4 (mm). beta3 <= 1.5 is what the config accepts.
_B2_BOUNDS = (0.05, 8.0)
_B3_BOUNDS = (0.0, 1.5)
_B4_BOUNDS = (-100.0, 100.0)
_LNB1_BOUNDS = (-60.0, 60.0)


@dataclass(frozen=True)
class FitOptions:
    """How to fit.

    :param loss: least-squares loss: ``soft_l1`` (default, robust: the paper's model has
        systematic errors beyond ±65° and below 10 mm that would otherwise pull the fit),
        ``huber``, or ``linear`` (plain least squares).
    :param f_scale_mv: the robust loss's soft margin in mV; None: 3 × a robust estimate
        (1.4826 · MAD) of the residual spread of a first plain least-squares pass.
    :param theta_max_deg, d_min_mm: the calibrated region is ``|theta| <= theta_max_deg`` and
        ``d >= d_min_mm`` (the paper's Fig. 2: 65° and 10 mm).
    :param fit_region: fit to the ``calibrated`` region only (default) or to ``all`` screened
        points, as the paper did. Eq. (1) cannot follow the near-field roll-off below ~10 mm
        (it rises without bound towards contact), so fitting those points drags beta2 and beta4
        far from the values that describe the working range; they are reported, not fitted.
    :param lam: reflectance gain of the calibration surface (1 for white paper, the paper's unit).
    :param min_points: fewest points a sensor needs after screening.
    :param min_theta_spread_deg: least spread of theta over the fitted points (beta3).
    :param min_w_spread_mm: least spread of the range w over the fitted points (beta2, beta4).
    :param max_nfev: cap on model evaluations per least-squares run (None: scipy's default).
    """

    loss: Loss = "soft_l1"
    f_scale_mv: float | None = None
    theta_max_deg: float = 65.0
    d_min_mm: float = 10.0
    fit_region: Literal["all", "calibrated"] = "calibrated"
    lam: float = 1.0
    min_points: int = 30
    min_theta_spread_deg: float = 10.0
    min_w_spread_mm: float = 10.0
    max_nfev: int | None = None


@dataclass(frozen=True)
class Screening:
    """Counts of a sensor's sweep points and why points were left out (each point is counted
    under the first reason that applies, in this order)."""

    n_total: int
    n_non_finite: int       # u, w or the signal was NaN/inf
    n_saturated: int        # clipped reading
    n_lateral: int          # |u| >= r: eq. (2)'s arcsine undefined (dropped as in the paper)
    n_contact: int          # d <= 0: surface at or behind the sensor face
    n_domain: int           # d + beta4 <= 0 at the fitted beta4 (eq. (1) undefined)
    n_outside_region: int   # left out of the fit by fit_region = calibrated
    n_fit: int              # points the fit used

    def as_dict(self) -> dict[str, int]:
        return {k: int(getattr(self, k)) for k in self.__dataclass_fields__}


@dataclass(frozen=True)
class ResidualStats:
    """Statistics of ``data - model`` over a set of points, mV."""

    n: int
    rms_mv: float
    mean_mv: float
    max_abs_mv: float

    @classmethod
    def of(cls, r: FloatArray) -> ResidualStats:
        if r.size == 0:
            return cls(0, math.nan, math.nan, math.nan)
        return cls(int(r.size), float(np.sqrt(np.mean(r * r))), float(np.mean(r)),
                   float(np.max(np.abs(r))))

    def as_dict(self) -> dict[str, float | int]:
        return {"n": self.n, "rms_mv": self.rms_mv, "mean_mv": self.mean_mv,
                "max_abs_mv": self.max_abs_mv}


#: Names of the regions residual statistics are reported over.
REGIONS = ("calibrated", "beyond_angle", "below_distance", "all")


@dataclass(frozen=True, eq=False)
class SensorFit:
    """One sensor's fitted eq. (1) parameters and how well they fit.

    :param beta: ``(beta1 mV·mm^beta2, beta2, beta3, beta4 mm)``.
    :param stderr: their standard errors, same units, from ``s² (JᵀWJ)⁻¹`` (W: the robust loss's
        IRLS weights, 1 for ``linear``; s²: the weighted residual variance, n - 4 dof).
    :param correlation: 4×4 correlation matrix of the parameter estimates.
    :param noise_var: mean squared residual in the calibrated region, mV² (the EKF's R entry).
    :param stats: residual statistics per region of :data:`REGIONS`.
    :param theta, d, residual, in_fit: the screened points (rad, mm, mV) for plots.
    """

    name: str
    beta: tuple[float, float, float, float]
    stderr: tuple[float, float, float, float]
    correlation: FloatArray
    noise_var: float
    screening: Screening
    stats: dict[str, ResidualStats]
    loss: str
    f_scale_mv: float
    nfev: int
    status: int
    message: str
    at_bound: tuple[str, ...]
    initial: tuple[float, float, float, float]
    theta: FloatArray = field(repr=False)
    d: FloatArray = field(repr=False)
    residual: FloatArray = field(repr=False)
    in_fit: BoolArray = field(repr=False)

    @property
    def n_points(self) -> int:
        return self.screening.n_fit


@dataclass(frozen=True, eq=False)
class CalibrationResult:
    """The fits of every sensor of a sweep, with the options and cylinder radius (mm) used."""

    fits: tuple[SensorFit, ...]
    options: FitOptions
    radius: float
    source: str


def fit_sweep(sweep: Sweep, radius: float, options: FitOptions | None = None) -> CalibrationResult:
    """Fit eq. (1) to every sensor of ``sweep`` (cylinder of ``radius`` mm). All sensors are
    fitted before anything is returned, so one bad sensor fails the whole calibration."""
    opts = options or FitOptions()
    if opts.loss not in LOSSES:
        raise CalibrationError(f"unknown loss {opts.loss!r}; use one of {', '.join(LOSSES)}")
    fits = tuple(fit_sensor(s, radius, opts) for s in sweep.sensors)
    return CalibrationResult(fits=fits, options=opts, radius=radius, source=sweep.source)


def fit_sensor(s: SensorSweep, radius: float, opts: FitOptions) -> SensorFit:
    """Screen one sensor's sweep, transform it by eq. (2) and fit eq. (1); see the module doc."""
    u, w, y = s.u, s.w, s.signal
    finite = np.isfinite(u) & np.isfinite(w) & np.isfinite(y)
    sat = s.saturated & finite
    lateral = finite & ~sat & (np.abs(np.where(finite, u, 0.0)) >= radius)
    keep = finite & ~sat & ~lateral
    theta, d = theta_d(u[keep], w[keep], radius)
    contact = d <= 0.0
    theta, d, yk, wk = theta[~contact], d[~contact], y[keep][~contact], w[keep][~contact]
    in_cal = (np.abs(theta) <= math.radians(opts.theta_max_deg)) & (d >= opts.d_min_mm)
    in_fit = in_cal.copy() if opts.fit_region == "calibrated" else np.ones(theta.shape, bool)
    counts = dict(n_total=s.n, n_non_finite=int((~finite).sum()), n_saturated=int(sat.sum()),
                  n_lateral=int(lateral.sum()), n_contact=int(contact.sum()))
    where = f"sensor {s.name}"
    _check_identifiable(where, theta[in_fit], d[in_fit], wk[in_fit],
                        {**counts, "n_outside_region": int((~in_fit).sum())}, opts)

    th_f, d_f, y_f = theta[in_fit], d[in_fit], yk[in_fit]
    b4_lo = max(_B4_BOUNDS[0], -float(d_f.min()) + 1e-3)   # keeps d + beta4 > 0 on every point
    lo = np.array([_LNB1_BOUNDS[0], _B2_BOUNDS[0], _B3_BOUNDS[0], b4_lo])
    hi = np.array([_LNB1_BOUNDS[1], _B2_BOUNDS[1], _B3_BOUNDS[1], _B4_BOUNDS[1]])
    p0 = _initial_guess(th_f, d_f, y_f, opts.lam, b4_lo)
    p0 = np.clip(p0, lo + 1e-9 * (hi - lo), hi - 1e-9 * (hi - lo))

    def fun(p: FloatArray) -> FloatArray:
        return _model(p, d_f, th_f, opts.lam) - y_f

    def jac(p: FloatArray) -> FloatArray:
        return _jacobian(p, d_f, th_f, opts.lam)

    res = _solve(fun, jac, p0, lo, hi, "linear", 1.0, opts, where)
    f_scale = 1.0
    if opts.loss != "linear":
        if opts.f_scale_mv is not None:
            f_scale = float(opts.f_scale_mv)
        else:
            mad = float(np.median(np.abs(res.fun - np.median(res.fun))))
            f_scale = max(3.0 * 1.4826 * mad, 1e-6)
        res = _solve(fun, jac, res.x, lo, hi, opts.loss, f_scale, opts, where)
    p = res.x
    b = _beta(p)
    stderr, corr = _standard_errors(where, p, res.fun, jac(p), opts.loss, f_scale)

    # Residuals over every screened point (not only the fitted ones), for the region statistics.
    dom = d + b[3] > 0.0
    resid = np.full(theta.shape, np.nan)
    resid[dom] = yk[dom] - sensor_response(d[dom], theta[dom], opts.lam, *b)
    beyond = np.abs(theta) > math.radians(opts.theta_max_deg)
    below = d < opts.d_min_mm
    ok = np.isfinite(resid)
    stats = {
        "calibrated": ResidualStats.of(resid[ok & in_cal]),
        "beyond_angle": ResidualStats.of(resid[ok & beyond]),
        "below_distance": ResidualStats.of(resid[ok & below]),
        "all": ResidualStats.of(resid[ok]),
    }
    cal = stats["calibrated"] if stats["calibrated"].n >= 5 else stats["all"]
    noise_var = max(cal.rms_mv ** 2, 1e-6)
    span = hi - lo
    at_bound = tuple(n for n, v, a, z, sp in zip(PARAM_NAMES, p, lo, hi, span, strict=True)
                     if min(v - a, z - v) <= 1e-6 * sp)
    if at_bound:
        log.warning("%s: %s at a bound of the fit (check the sweep)", where, ", ".join(at_bound))
    scr = Screening(**counts, n_domain=int((~dom).sum()),
                    n_outside_region=int((~in_fit).sum()), n_fit=int(in_fit.sum()))
    return SensorFit(
        name=s.name, beta=b, stderr=stderr, correlation=corr, noise_var=noise_var,
        screening=scr, stats=stats, loss=opts.loss, f_scale_mv=f_scale, nfev=int(res.nfev),
        status=int(res.status), message=str(res.message), at_bound=at_bound, initial=_beta(p0),
        theta=theta, d=d, residual=resid, in_fit=in_fit)


# -- pieces -----------------------------------------------------------------------------------


def _beta(p: FloatArray) -> tuple[float, float, float, float]:
    return (float(math.exp(p[0])), float(p[1]), float(p[2]), float(p[3]))


def _model(p: FloatArray, d: FloatArray, theta: FloatArray, lam: float) -> FloatArray:
    """Eq. (1) at internal parameters ``p = (ln beta1, beta2, beta3, beta4)``, mV."""
    return sensor_response(d, theta, lam, math.exp(p[0]), p[1], p[2], p[3])


def _jacobian(p: FloatArray, d: FloatArray, theta: FloatArray, lam: float) -> FloatArray:
    """∂h/∂p of eq. (1), (n, 4): ∂h/∂ln beta1 = beta1 ∂h/∂beta1 = h, the rest analytic."""
    b1 = math.exp(p[0])
    _, part = sensor_response_partials(d, theta, lam, b1, p[1], p[2], p[3])
    return np.column_stack([part.beta1 * b1, part.beta2, part.beta3, part.beta4])


_REASONS = {"n_non_finite": "non-finite", "n_saturated": "saturated", "n_lateral": "|u| >= r",
            "n_contact": "d <= 0", "n_outside_region": "outside the calibrated region"}


def _check_identifiable(where: str, theta: FloatArray, d: FloatArray, w: FloatArray,
                        counts: dict[str, int], opts: FitOptions) -> None:
    """Refuse sweeps that cannot determine beta1..beta4, with a message saying why."""
    n = int(theta.size)
    if n < opts.min_points:
        dropped = ", ".join(f"{v} {_REASONS[k]}" for k, v in counts.items() if k in _REASONS and v)
        raise CalibrationError(
            f"{where}: only {n} usable sweep points (of {counts['n_total']}; dropped: "
            f"{dropped or 'none'}), need at least {opts.min_points} to determine beta1..beta4")
    spread = math.degrees(float(np.ptp(theta)))
    if spread < opts.min_theta_spread_deg:
        raise CalibrationError(
            f"{where}: no angle spread: theta covers only {spread:.2f} deg, need at least "
            f"{opts.min_theta_spread_deg:g} deg to determine beta3 (sweep the lateral offset u)")
    wspread = float(np.ptp(w))
    if wspread < opts.min_w_spread_mm:
        raise CalibrationError(
            f"{where}: no distance spread: the range w covers only {wspread:.2f} mm, need at "
            f"least {opts.min_w_spread_mm:g} mm to determine beta2 and beta4 (sweep the range w)")


def _initial_guess(theta: FloatArray, d: FloatArray, y: FloatArray, lam: float,
                   b4_lo: float) -> FloatArray:
    """Start point ``(ln beta1, beta2, beta3, beta4)``: for each (beta3, beta4) on a grid, a
    weighted log-linear fit of ``ln(y / (lam cos(beta3 theta))) = ln beta1 - beta2 ln(d + beta4)``
    on the near-axis points with a positive signal; keep the one with the least mV residual."""
    sel = (y > 0.0) & (np.abs(theta) < math.radians(35.0))
    if sel.sum() < 10:
        sel = y > 0.0
    if sel.sum() < 4:
        raise CalibrationError("too few positive signals to start the fit (is the sensor connected?)")
    th, dd, yy = theta[sel], d[sel], y[sel]
    om = yy / yy.sum()           # weights between the log-domain weight (y²) and none
    best = (math.inf, np.array([math.log(max(float(yy.max()), 1e-9)), 2.0, 1.0, 0.0]))
    for b4 in np.linspace(max(b4_lo, -30.0) + 1e-3, 30.0, 41):
        x = np.log(dd + b4)
        mx = float(om @ x)
        vx = float(om @ (x - mx) ** 2)
        if not vx > 0.0:
            continue
        for b3 in (0.6, 0.8, 1.0, 1.2, 1.4):
            # Closed-form weighted regression z = ln beta1 - beta2 x (no BLAS call per cell).
            z = np.log(yy / (lam * np.cos(b3 * th)))
            mz = float(om @ z)
            b2 = -float(om @ ((x - mx) * (z - mz))) / vx
            lnb1 = mz + b2 * mx
            if not (math.isfinite(lnb1) and _B2_BOUNDS[0] < b2 < _B2_BOUNDS[1]):
                continue
            p = np.array([lnb1, b2, b3, b4])
            r = _model(p, d, theta, lam) - y
            sse = float(np.dot(r, r))
            if sse < best[0]:
                best = (sse, p)
    return best[1]


def _solve(fun: Callable[[FloatArray], FloatArray], jac: Callable[[FloatArray], FloatArray],
           p0: FloatArray, lo: FloatArray, hi: FloatArray, loss: str, f_scale: float,
           opts: FitOptions, where: str) -> OptimizeResult:
    try:
        res = least_squares(fun, p0, jac=jac, bounds=(lo, hi), method="trf", loss=loss,
                            f_scale=f_scale, x_scale="jac", max_nfev=opts.max_nfev,
                            xtol=1e-10, ftol=1e-10, gtol=1e-10)
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise CalibrationError(f"{where}: the fit failed: {exc}") from exc
    if res.status <= 0 or not np.all(np.isfinite(res.x)) or not np.all(np.isfinite(res.fun)):
        raise CalibrationError(
            f"{where}: the fit did not converge ({loss} loss, {res.nfev} evaluations: "
            f"{res.message}); no calibration written")
    return res


def _standard_errors(where: str, p: FloatArray, r: FloatArray, J: FloatArray, loss: str,
                     f_scale: float) -> tuple[tuple[float, float, float, float], FloatArray]:
    """Standard errors of beta1..beta4 from ``cov(p) = s² (JᵀWJ)⁻¹`` (W: IRLS weights of the
    loss, ``rho'((r/f)²)``; s² = Σ W r² / (n - 4)), mapped to beta1 by the delta method."""
    z = (r / f_scale) ** 2
    if loss == "soft_l1":
        wts = 1.0 / np.sqrt(1.0 + z)
    elif loss == "huber":
        wts = np.where(z <= 1.0, 1.0, 1.0 / np.sqrt(np.maximum(z, 1.0)))
    else:
        wts = np.ones_like(r)
    n = r.size
    jw = J * np.sqrt(wts)[:, None]
    norms = np.linalg.norm(jw, axis=0)
    if np.any(norms == 0.0) or not np.all(np.isfinite(norms)):
        bad = [PARAM_NAMES[i] for i in np.flatnonzero(~(norms > 0.0))]
        raise CalibrationError(f"{where}: the sweep does not determine {', '.join(bad)} "
                               "(the model does not depend on it at these points)")
    jn = jw / norms
    sv = np.linalg.svd(jn, compute_uv=False)
    if sv[-1] < 1e-9 * sv[0]:
        raise CalibrationError(
            f"{where}: the sweep does not determine beta1..beta4 independently (condition "
            f"number {sv[0] / max(sv[-1], 1e-300):.3g}); widen the sweep in angle and distance")
    s2 = float(np.sum(wts * r * r) / max(n - 4, 1))
    cov_n = np.linalg.inv(jn.T @ jn)
    cov = s2 * cov_n / np.outer(norms, norms)
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    sd = np.sqrt(np.diag(cov_n))
    corr = cov_n / np.outer(sd, sd)
    b1 = math.exp(p[0])
    return (float(b1 * se[0]), float(se[1]), float(se[2]), float(se[3])), corr
