#!/usr/bin/env python3
"""Observability of a PSN layout: the position over the working range, the object's size and
orientation, and which objects the layout can tell apart (eqs. (1), (2), (4)).

**Position** (the config's cylinder, as the filter runs today). For each object position
``(q1, q2)`` on a grid (default |q1| <= 12 mm, q2 = 40..150 mm, lambda = 1) this stacks the
sensors' measurement Jacobian H = dh/dx (eq. (4), one row per sensor) over the statically
observable states ``(q1, q2, lambda)`` and prints, at the config's R: the smallest singular
value and condition number of H (lambda in percent), the one-frame Cramer-Rao bounds
sqrt(diag(J^-1)) with J = H^T R^-1 H, corr(q2, lambda), and how many sensors are in the model.

**Object models** (``--objects``, on one or more ``--layouts``). With the product's object
models (:mod:`psn_daemon.model`: the cylinder with its radius as a state, the flat surface by
its nearest point to the palm) this computes at each range (the distance of the object's
nearest surface from the palm, object centred in front of it):

- the posterior Cramer-Rao bound (Van Trees) of a static object,
  ``C = (J_prior + H^T W H)^-1`` over the static states (``q1, q2, lambda`` and the radius),
  with ``W = (R / N + diag((e h)^2))^-1``: one frame (N = 1, e = 0: the sensors' noise alone)
  and a window of N frames at the board's rate (``--window-s``, 0.5 s) with a relative model
  error ``e`` (``--model-error-rel``, 1 %, the supervisor's) that averaging cannot remove.
  The prior is the config's P0 for position and reflectance and the radius state's prior
  (its ``radius_sigma`` over the model's 10..80 mm). Only sensors that meet the surface within
  65 deg and beyond 10 mm count (where the paper's Fig. 2 shows eq. (1) holding). Reported:
  sd of the radius (cylinder), of the plane's orientation ``phi = atan2(q1, q2)`` and of its
  distance;
- the distinguishability of classes: for a truth of one class (or an object outside every
  model, cast by the simulated world's own geometry with eq. (1)'s law), the minimum over the
  other models' parameters of the Mahalanobis distance between predicted signal vectors,
  ``Delta^2 = min sum_i (h_B,i(p) - y_i)^2 / (R_i / N + ((e_A,i y_i)^2 + (e_B,i h_B,i)^2) / 2)``
  (``e_A``, ``e_B``: the model errors of the truth's and of the hypothesis's view of each
  sensor, rising smoothly from ``e`` to 100 % beyond 65 deg and below 10 mm, so that grazing
  views carry no evidence; a sensor that misses the object reads 0, which is evidence too). Two Gaussian
  hypotheses ``Delta`` apart are told apart with error ``Phi(-Delta / 2)``: ``Delta >= 3.29``
  is at least 95 % correct.

``--plot DIR`` writes the maps as PNGs (``observability_*.png``), ``--markdown [PAGE]`` the
tables into ``docs/observability.md`` (its date, machine and command line, like the
benchmarks).

Usage: ``tools/observability.py [--config config/psn4.yaml] [--objects] [--layouts A.yaml B.yaml]
[--plot docs/img] [--markdown]`` (layouts default to config/psn4.yaml and config/psn8.yaml).
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.stats import norm

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from psn_daemon.config import load_config  # noqa: E402
from psn_daemon.model import objects as model_objects  # noqa: E402
from psn_daemon.model.measurement import Measurement, SensorArray, measure  # noqa: E402
from psn_daemon.model.objects import CylinderRadius  # noqa: E402
from psn_daemon.sim.objects import (  # noqa: E402
    Cylinder,
    Edge,
    Plane,
    Rays,
    Shape,
    SphereSpecular,
    TwoCylinders,
)
from psn_daemon.sim.truth import TruthModel, TruthParams  # noqa: E402

FloatArray = NDArray[np.float64]
COLS = (0, 2, 4)   # q1, q2, lambda
LAM_UNIT = 0.01    # lambda measured in % for the singular values
#: the radius prior of the posterior bound, mm: the product's radius state's prior sigma
RADIUS_PRIOR_SD = CylinderRadius().radius_sigma
#: Delta at which two hypotheses are told apart with >= 95 % probability: 2 Phi^-1(0.95)
DELTA_95 = 2.0 * float(norm.ppf(0.95))
LAM = 0.8          # the reflectance of the object scenarios
#: eq. (1) is trusted within this incidence and beyond this distance (paper Fig. 2: the
#: systematic errors are large beyond ±65 deg and below 10 mm); other sensors are left out
TRUSTED_THETA_DEG = 65.0
TRUSTED_D_MM = 10.0


# -- position (the config's cylinder) -------------------------------------------------------------


def analyse(cfg_path: Path, q1_max: float, q2_lo: float, q2_hi: float, step: float) -> dict[str, np.ndarray]:
    cfg = load_config(cfg_path)
    arr = SensorArray.from_config(cfg)
    r_inv = 1.0 / cfg.r_diag()
    q1s = np.arange(-q1_max, q1_max + 1e-9, step)
    q2s = np.arange(q2_lo, q2_hi + 1e-9, step)
    shape = (q2s.size, q1s.size)
    out = {k: np.full(shape, np.nan) for k in ("smin", "cond", "sd_q1", "sd_q2", "sd_lam", "corr", "n_valid")}
    for i, q2 in enumerate(q2s):
        for j, q1 in enumerate(q1s):
            m = measure(np.array([q1, 0.0, q2, 0.0, 1.0]), arr)
            H = m.H[m.valid][:, COLS]
            out["n_valid"][i, j] = m.valid.sum()
            if H.shape[0] < 3:
                continue
            Hs = H * np.array([1.0, 1.0, LAM_UNIT]) * np.sqrt(r_inv[m.valid])[:, None]
            sv = np.linalg.svd(Hs, compute_uv=False)
            out["smin"][i, j] = sv[-1]
            out["cond"][i, j] = sv[0] / sv[-1]
            J = H.T @ (H * r_inv[m.valid][:, None])
            C = np.linalg.inv(J)
            sd = np.sqrt(np.diag(C))
            out["sd_q1"][i, j], out["sd_q2"][i, j], out["sd_lam"][i, j] = sd[0], sd[1], sd[2] * 100
            out["corr"][i, j] = C[1, 2] / (sd[1] * sd[2])
    out["q1"], out["q2"] = q1s, q2s
    return out


def print_position(res: dict[str, np.ndarray], cfg: Path, q1: float, q2: Sequence[float],
                   step: float) -> None:
    print(f"{cfg}: |q1| <= {q1:g} mm, q2 = {q2[0]:g}..{q2[1]:g} mm, lambda = 1, R = I")
    nv = res["n_valid"]
    print(f"sensors in the model's domain: min {int(np.nanmin(nv))}, max {int(np.nanmax(nv))} "
          f"(of {int(np.nanmax(nv))}) over {nv.size} grid points")
    print("\nper q2 row, over q1 (worst of the row):")
    print("   q2 mm   smin mV/unit   cond H   CRLB sd q1 mm   sd q2 mm   sd lambda %   corr(q2,lambda)")
    for i, row_q2 in enumerate(res["q2"]):
        if i % max(1, round(10.0 / step)) and i != len(res["q2"]) - 1:
            continue
        corr = res["corr"][i][np.nanargmax(np.abs(res["corr"][i]))]
        print(f"  {row_q2:6.1f}   {np.nanmin(res['smin'][i]):12.3f}   {np.nanmax(res['cond'][i]):6.1f}"
              f"   {np.nanmax(res['sd_q1'][i]):13.3f}   {np.nanmax(res['sd_q2'][i]):8.3f}"
              f"   {np.nanmax(res['sd_lam'][i]):11.3f}   {corr:+15.4f}")
    print("\nover the whole working range:")
    print(f"  smallest singular value (lambda in %): min {np.nanmin(res['smin']):.3f} mV per unit")
    print(f"  condition number of H:                 max {np.nanmax(res['cond']):.1f}")
    print(f"  one-sample CRLB: sd q1 <= {np.nanmax(res['sd_q1']):.3f} mm, sd q2 <= "
          f"{np.nanmax(res['sd_q2']):.3f} mm, sd lambda <= {np.nanmax(res['sd_lam']):.3f} %")
    print(f"  |corr(q2, lambda)| max {np.nanmax(np.abs(res['corr'])):.4f}")


# -- layouts and models -----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Layout:
    """A config's sensors as arrays: poses in G (mm, unit directions), eq. (1)'s betas (m, 4),
    the noise variances R (mV^2), the board's rate (Hz) and the prior variances of P0 for
    ``q1, q2, lambda``."""

    name: str
    arr: SensorArray
    r_var: FloatArray
    rate_hz: float
    prior_var: tuple[float, float, float]

    @classmethod
    def from_config(cls, path: Path) -> Layout:
        cfg = load_config(path)
        p0 = cfg.filter.p0
        return cls(path.stem, SensorArray.from_config(cfg), np.asarray(cfg.r_diag(), float),
                   cfg.filter.rate_hz, (p0[0], p0[2], p0[4]))

    @property
    def m(self) -> int:
        return self.arr.m

    def rays(self) -> Rays:
        a = self.arr
        return Rays(a.sx, a.sy, a.cos_a, a.sin_a)


@dataclass(frozen=True)
class ObjectModel:
    """One of the product's object models over its static parameters ``p`` (the velocities
    are not seen by one frame): ``h(p, layout) -> (m,)`` mV and ``jac(p, layout) -> (m, k)``,
    zero rows where a sensor is out of the model; ``lo``, ``hi`` bound the fit."""

    name: str
    params: tuple[str, ...]
    h: Callable[[FloatArray, Layout], FloatArray]
    jac: Callable[[FloatArray, Layout], FloatArray]
    lo: tuple[float, ...]
    hi: tuple[float, ...]

    def geometry(self, p: FloatArray, lay: Layout) -> tuple[FloatArray, FloatArray]:
        """``(d, theta)`` per sensor of the object at ``p``, ray-cast by the simulated world
        (:mod:`psn_daemon.sim.objects`): where each line of sight meets it, to judge where eq.
        (1) holds."""
        shape: Shape = Cylinder(float(p[3])) if self.name == "cylinder" else Plane()
        return shape.cast(np.full(lay.m, p[0]), np.full(lay.m, p[1]), lay.rays())


def _product_models() -> tuple[ObjectModel, ObjectModel]:
    """The product's cylinder with its radius as a state and its flat surface
    (:mod:`psn_daemon.model.objects`), over their static states: ``(q1, q2, lambda, r)`` and
    ``(q1, q2, lambda)``."""
    cr, pm = CylinderRadius(), model_objects.Plane()

    def cyl_m(p: FloatArray, lay: Layout) -> Measurement:
        return cr.measure(np.array([p[0], 0.0, p[1], 0.0, p[2], p[3]]), lay.arr)

    def pl_m(p: FloatArray, lay: Layout) -> Measurement:
        return pm.measure(np.array([p[0], 0.0, p[1], 0.0, p[2]]), lay.arr)

    cyl = ObjectModel("cylinder", ("q1", "q2", "lambda", "r"),
                      lambda p, lay: cyl_m(p, lay).h, lambda p, lay: cyl_m(p, lay).H[:, (0, 2, 4, 5)],
                      (-150.0, 5.0, 0.02, cr.radius_range[0]), (150.0, 400.0, 10.0, cr.radius_range[1]))
    plane = ObjectModel("plane", ("q1", "q2", "lambda"),
                        lambda p, lay: pl_m(p, lay).h, lambda p, lay: pl_m(p, lay).H[:, COLS],
                        (-150.0, 3.0, 0.02), (150.0, 400.0, 10.0))
    return cyl, plane


# -- truths outside the models ---------------------------------------------------------------------


def shape_signal(shape: Shape, q1: float, q2: float, lam: float, lay: Layout
                 ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The signals (mV) of a shape of the simulated world (:mod:`psn_daemon.sim.objects`,
    ray-cast) at reference point ``(q1, q2)`` with eq. (1)'s own law (the noiseless signal of an
    object, whether or not a model of the product covers it), and its ``(d, theta)``."""
    truth = TruthModel(TruthParams(kind="eq1"), lay.arr.beta, 32.75)
    d, theta = shape.cast(np.full(lay.m, q1), np.full(lay.m, q2), lay.rays())
    y = truth.response_dtheta(d, theta, lam, angle=shape.angle_factor(theta, lay.arr.beta[:, 2]))
    return y, d, theta


# -- bounds -----------------------------------------------------------------------------------------


def trusted(d: FloatArray, theta: FloatArray) -> FloatArray:
    """Sensors that see the object within eq. (1)'s trusted incidence and distance
    (:data:`TRUSTED_THETA_DEG`, :data:`TRUSTED_D_MM`)."""
    return np.isfinite(d) & (np.abs(theta) <= math.radians(TRUSTED_THETA_DEG)) & (d >= TRUSTED_D_MM)


def model_error(d: FloatArray, theta: FloatArray, e: float) -> FloatArray:
    """Relative model error of each sensor's view: ``e`` where eq. (1) is trusted, rising
    smoothly (logistic, 2.5 deg and 1.5 mm wide) to 1 beyond :data:`TRUSTED_THETA_DEG` and
    below :data:`TRUSTED_D_MM`; misses (``d`` inf) read 0 whatever the error."""
    with np.errstate(over="ignore", invalid="ignore"):
        a = 1.0 / (1.0 + np.exp(-(np.degrees(np.abs(theta)) - TRUSTED_THETA_DEG) / 2.5))
        n = 1.0 / (1.0 + np.exp(-(TRUSTED_D_MM - np.where(np.isfinite(d), d, 1e9)) / 1.5))
    return e + (1.0 - e) * np.maximum(a, n)


def posterior_crb(model: ObjectModel, p: FloatArray, lay: Layout, n_frames: float,
                  model_error_rel: float) -> FloatArray:
    """The posterior Cramer-Rao bound (Van Trees) of a static object at ``p``:
    ``(J_prior + H^T W H)^-1`` over the model's static parameters, ``W = (R / N + (e h)^2)^-1``
    with ``e`` from :func:`model_error`, over the sensors that see the object where eq. (1)
    is trusted (a miss has no derivative; near a cylinder's tangent ``dh/dq`` grows without
    bound while the model there is worst, so such a view would invent information)."""
    d, theta = model.geometry(p, lay)
    seen = trusted(d, theta)
    h = model.h(p, lay)
    w = 1.0 / (lay.r_var / n_frames + (model_error(d, theta, model_error_rel) * h) ** 2)
    H = model.jac(p, lay)[seen]
    prior = list(lay.prior_var) + [RADIUS_PRIOR_SD ** 2] * (len(p) - 3)
    J = np.diag(1.0 / np.asarray(prior)) + H.T @ (H * w[seen][:, None])
    return np.linalg.inv(J)


def min_distance(y: FloatArray, e_truth: FloatArray, model: ObjectModel,
                 starts: Sequence[FloatArray], lay: Layout, n_frames: float,
                 model_error_rel: float) -> tuple[float, FloatArray]:
    """``Delta``: the smallest distance from the signals ``y`` (relative model errors
    ``e_truth``) to a prediction of ``model`` (module docstring), from several starts (the cost
    is not convex); the distance and the minimiser."""
    lo, hi = np.asarray(model.lo), np.asarray(model.hi)
    noise = lay.r_var / n_frames
    ey2 = (e_truth * y) ** 2

    cache: dict[bytes, tuple[FloatArray, FloatArray]] = {}

    def scaled(p: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Residual and its Jacobian with the weights held (Gauss-Newton on the reweighted
        problem: the weights move slowly with p, the residual fast)."""
        key = p.tobytes()
        if key not in cache:
            h = model.h(p, lay)
            e = model_error(*model.geometry(p, lay), model_error_rel)
            sw = 1.0 / np.sqrt(noise + 0.5 * (ey2 + (e * h) ** 2))
            cache.clear()
            cache[key] = (sw * (h - y), sw[:, None] * model.jac(p, lay))
        return cache[key]

    best = (math.inf, np.asarray(starts[0], float))
    for p0 in starts:
        p0 = np.clip(np.asarray(p0, float), lo + 1e-6, hi - 1e-6)
        fit = least_squares(lambda p: scaled(p)[0], p0, jac=lambda p: scaled(p)[1],
                            bounds=(lo, hi), x_scale="jac", xtol=1e-9, ftol=1e-10, max_nfev=100)
        dist = float(np.sqrt(2.0 * fit.cost))
        if dist < best[0]:
            best = (dist, fit.x)
    return best


# -- the analyses -----------------------------------------------------------------------------------

RADII = (15.0, 25.0, 32.75, 50.0, 70.0)
TILTS_DEG = (0.0, 20.0)


@dataclass(frozen=True)
class Truth:
    """One object in front of the palm: ``signal(range) -> (y, d, theta)`` (range = its
    nearest surface's distance from the palm, mm) and the models it is to be told from."""

    label: str
    signal: Callable[[float], tuple[FloatArray, FloatArray, FloatArray]]
    others: tuple[ObjectModel, ...]


def starts(model: ObjectModel, rho: float) -> list[FloatArray]:
    """Starts of the fit of ``model`` to an object whose surface is ``rho`` mm away."""
    if model.name == "cylinder":
        return [np.array([0.0, rho + r, LAM, r]) for r in (12.0, 25.0, 45.0, 75.0)]
    return [np.array([rho * math.sin(math.radians(a)), rho * math.cos(math.radians(a)), LAM])
            for a in (0.0, -15.0, 15.0)]


def truths(lay: Layout, cyl: ObjectModel, plane: ObjectModel) -> list[Truth]:
    """The objects of the analysis: cylinders of the issue's radii, plates facing and tilted
    (models of the product), and a box's edge, a specular ball and two cylinders (outside
    them, cast by the simulated world), each centred in front of the palm."""
    def model_truth(model: ObjectModel, p: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        return (model.h(p, lay), *model.geometry(p, lay))

    out: list[Truth] = []
    for r in RADII:
        out.append(Truth(f"cylinder r = {r:g} mm", lambda rho, r=r: model_truth(
            cyl, np.array([0.0, rho + r, LAM, r])), (plane,)))
    for a in TILTS_DEG:
        s, c = math.sin(math.radians(a)), math.cos(math.radians(a))
        out.append(Truth(f"plane, tilted {a:g} deg", lambda rho, s=s, c=c: model_truth(
            plane, np.array([rho * s, rho * c, LAM])), (cyl,)))
    shapes: list[tuple[str, Shape, float]] = [
        ("edge 90 deg, pointing at the palm", Edge(90.0, 90.0, 80.0), 0.0),
        ("edge 90 deg, turned 15 deg", Edge(90.0, 105.0, 80.0), 0.0),
        ("specular ball r = 30 mm", SphereSpecular(30.0, 10.0, 0.1), 30.0),
        ("two cylinders r = 18 mm, 40 mm apart", TwoCylinders((18.0, 18.0), 40.0, 0.0), 18.0),
    ]
    for label, shape, offset in shapes:
        out.append(Truth(label, lambda rho, shape=shape, offset=offset:
                         shape_signal(shape, 0.0, rho + offset, LAM, lay), (cyl, plane)))
    return out


WINDOWS = (("one", 1.0, 0.0), ("window", None, None))


def distinguish(lay: Layout, cyl: ObjectModel, plane: ObjectModel, ranges: FloatArray,
                n_frames: float, model_error_rel: float) -> dict[str, dict[str, FloatArray]]:
    """Per truth: Delta of one frame (noise only) and of the window (N frames, model error)
    against its nearest other model at each range; NaN where no sensor sees the object."""
    out: dict[str, dict[str, FloatArray]] = {}
    for tr in truths(lay, cyl, plane):
        res = {key: np.full(ranges.size, np.nan) for key, _, _ in WINDOWS}
        for k, rho in enumerate(ranges):
            y, d, theta = tr.signal(float(rho))
            if not np.any(y > 0.0):
                continue
            for key, n, e in WINDOWS:
                n = n_frames if n is None else n
                e = model_error_rel if e is None else e
                res[key][k] = min(min_distance(y, model_error(d, theta, e), mo,
                                               starts(mo, float(rho)), lay, n, e)[0]
                                  for mo in tr.others)
        out[tr.label] = res
    return out


def size_bounds(lay: Layout, cyl: ObjectModel, plane: ObjectModel, ranges: FloatArray,
                n_frames: float, model_error_rel: float) -> dict[str, dict[str, FloatArray]]:
    """sd of the radius (cylinders of RADII, mm) and of the plane's orientation (deg) and
    distance (mm) at each range: one frame (noise only) and the window (N frames, model
    error)."""
    out: dict[str, dict[str, FloatArray]] = {}
    for r in RADII:
        res = {key: np.full(ranges.size, np.nan) for key, _, _ in WINDOWS}
        for k, rho in enumerate(ranges):
            p = np.array([0.0, rho + r, LAM, r])
            for key, n, e in WINDOWS:
                res[key][k] = math.sqrt(posterior_crb(
                    cyl, p, lay, n_frames if n is None else n,
                    model_error_rel if e is None else e)[3, 3])
        out[f"cylinder r = {r:g} mm"] = res
    for a in TILTS_DEG:
        s, c = math.sin(math.radians(a)), math.cos(math.radians(a))
        res = {f"{key}_{q}": np.full(ranges.size, np.nan)
               for key, _, _ in WINDOWS for q in ("phi", "dist")}
        for k, rho in enumerate(ranges):
            p = np.array([rho * s, rho * c, LAM])
            # phi = atan2(q1, q2), D = |q|: the delta method on the (q1, q2) block
            g_phi = np.array([c, -s]) / rho
            g_d = np.array([s, c])
            for key, n, e in WINDOWS:
                C = posterior_crb(plane, p, lay, n_frames if n is None else n,
                                  model_error_rel if e is None else e)[:2, :2]
                res[f"{key}_phi"][k] = math.degrees(math.sqrt(g_phi @ C @ g_phi))
                res[f"{key}_dist"][k] = math.sqrt(g_d @ C @ g_d)
        out[f"plane, tilted {a:g} deg"] = res
    return out


def radius_map(lay: Layout, cyl: ObjectModel, q1s: FloatArray, ranges: FloatArray, r: float,
               n_frames: float, model_error_rel: float) -> FloatArray:
    """sd of the radius (window, mm) over range x lateral offset for a cylinder of radius
    ``r``; NaN where fewer than 2 sensors see it where eq. (1) is trusted."""
    out = np.full((ranges.size, q1s.size), np.nan)
    for i, rho in enumerate(ranges):
        for j, q1 in enumerate(q1s):
            p = np.array([q1, rho + r, LAM, r])
            if np.count_nonzero(trusted(*cyl.geometry(p, lay))) < 2:
                continue
            out[i, j] = math.sqrt(posterior_crb(cyl, p, lay, n_frames, model_error_rel)[3, 3])
    return out


def told_apart(ranges: FloatArray, delta: FloatArray, threshold: float = DELTA_95) -> str:
    """The ranges at which ``delta >= threshold``, as intervals (``"30-60, 90 mm"``), or
    ``"never"``."""
    ok = np.nan_to_num(delta, nan=0.0) >= threshold
    spans: list[str] = []
    k = 0
    while k < ok.size:
        if not ok[k]:
            k += 1
            continue
        j = k
        while j + 1 < ok.size and ok[j + 1]:
            j += 1
        spans.append(f"{ranges[k]:g}" if j == k else f"{ranges[k]:g}-{ranges[j]:g}")
        k = j + 1
    return ", ".join(spans) + " mm" if spans else "never"


# -- output -----------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class LayoutResult:
    """Everything the object analysis found for one layout."""

    layout: Layout
    ranges: FloatArray
    sizes: dict[str, dict[str, FloatArray]]
    classes: dict[str, dict[str, FloatArray]]
    map_q1: FloatArray
    map_ranges: FloatArray
    radius_map: FloatArray


def analyse_objects(path: Path, ranges: FloatArray, window_s: float, model_error_rel: float,
                    models: tuple[ObjectModel, ObjectModel]) -> LayoutResult:
    lay = Layout.from_config(path)
    cyl, plane = models
    n = max(1.0, round(window_s * lay.rate_hz))
    q1s = np.arange(-20.0, 20.01, 2.5)
    map_ranges = np.arange(float(ranges[0]), float(ranges[-1]) + 0.01, 5.0)
    return LayoutResult(lay, ranges, size_bounds(lay, cyl, plane, ranges, n, model_error_rel),
                        distinguish(lay, cyl, plane, ranges, n, model_error_rel), q1s, map_ranges,
                        radius_map(lay, cyl, q1s, map_ranges, 32.75, n, model_error_rel))


def _fmt(v: float, digits: int = 2) -> str:
    return "–" if not np.isfinite(v) else f"{v:.{digits}f}"


def tables(results: Sequence[LayoutResult]) -> list[tuple[str, list[str], list[list[str]]]]:
    """The three tables (title, header, rows): radius sd, plane orientation and distance sd
    (the window), and Delta against the nearest other model with the ranges at which the
    classes are told apart."""
    rng = [f"{r:g} mm" for r in results[0].ranges]
    radius = [[res.layout.name, k.removeprefix("cylinder ")] + [_fmt(x) for x in v["window"]]
              for res in results for k, v in res.sizes.items() if k.startswith("cylinder")]
    plane = [[res.layout.name, k.removeprefix("plane, "), q]
             + [_fmt(x) for x in v[f"window_{key}"]]
             for res in results for k, v in res.sizes.items() if k.startswith("plane")
             for key, q in (("phi", "orientation, deg"), ("dist", "distance, mm"))]
    cls = []
    for res in results:
        for k, v in res.classes.items():
            cls.append([res.layout.name, k] + [_fmt(x, 1) for x in v["window"]]
                       + [told_apart(res.ranges, v["window"])])
    return [
        ("Radius of a cylinder: sd (mm), posterior CRB over the window", ["layout", "radius", *rng],
         radius),
        ("Flat surface: sd of its orientation and distance, posterior CRB over the window",
         ["layout", "plate", "sd of", *rng], plane),
        ("Classes: Delta to the nearest other model over the window (>= 3.29: told apart on "
         ">= 95 % of decisions)", ["layout", "object", *rng, "told apart at"], cls),
    ]


def print_objects(results: Sequence[LayoutResult], window_s: float, e: float) -> None:
    print(f"\nobject models: window {window_s:g} s, model error {100 * e:g} %, "
          f"lambda {LAM:g}, object centred, range = nearest surface from the palm")
    for title, header, rows in tables(results):
        print(f"\n{title}")
        widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
        for row in [header, *rows]:
            print("  " + "  ".join(str(c).rjust(w) for c, w in zip(row, widths, strict=True)))


def plot(results: Sequence[LayoutResult], out: Path) -> list[Path]:
    """The maps as PNGs in ``out``: radius sd against range, the radius map over lateral offset
    and range, the plane's orientation sd, and Delta of every object."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    n = len(results)
    paths: list[Path] = []

    def save(fig: plt.Figure, name: str) -> None:
        # fixed margins: tight_layout costs seconds a figure and these all look alike
        fig.subplots_adjust(left=0.07, right=0.97, bottom=0.13, top=0.9, wspace=0.22)
        p = out / f"observability_{name}.png"
        fig.savefig(p, dpi=100)
        plt.close(fig)
        paths.append(p)

    fig, axs = plt.subplots(1, n, figsize=(5.2 * n, 4), sharey=True, squeeze=False)
    for ax, res in zip(axs[0], results, strict=True):
        for k, v in res.sizes.items():
            if k.startswith("cylinder"):
                line, = ax.semilogy(res.ranges, v["window"], marker="o", ms=3, label=k[9:])
                ax.semilogy(res.ranges, v["one"], ls=":", color=line.get_color())
        ax.axhline(2.0, color="0.5", lw=0.8, ls="--")
        ax.set(title=f"{res.layout.name}: radius sd (solid: window, dotted: one frame)",
               xlabel="range of the nearest surface, mm", ylabel="sd of r, mm")
        ax.legend(fontsize=8)
    save(fig, "radius")

    fig, axs = plt.subplots(1, n, figsize=(5.2 * n, 4), squeeze=False)
    for ax, res in zip(axs[0], results, strict=True):
        im = ax.pcolormesh(res.map_q1, res.map_ranges, res.radius_map, shading="nearest",
                           norm=matplotlib.colors.LogNorm(0.1, 20.0), cmap="viridis_r")
        ax.set(title=f"{res.layout.name}: radius sd, r = 32.75 mm (window)",
               xlabel="lateral offset q1, mm", ylabel="range of the nearest surface, mm")
        fig.colorbar(im, ax=ax, label="sd of r, mm")
    save(fig, "radius_map")

    fig, axs = plt.subplots(1, n, figsize=(5.2 * n, 4), sharey=True, squeeze=False)
    for ax, res in zip(axs[0], results, strict=True):
        for k, v in res.sizes.items():
            if k.startswith("plane"):
                line, = ax.semilogy(res.ranges, v["window_phi"], marker="o", ms=3, label=k[7:])
                ax.semilogy(res.ranges, v["one_phi"], ls=":", color=line.get_color())
        ax.set(title=f"{res.layout.name}: plate orientation sd", xlabel="range, mm",
               ylabel="sd of the orientation, deg")
        ax.legend(fontsize=8)
    save(fig, "plane")

    fig, axs = plt.subplots(1, n, figsize=(5.6 * n, 4.4), sharey=True, squeeze=False)
    for ax, res in zip(axs[0], results, strict=True):
        for k, v in res.classes.items():
            ax.semilogy(res.ranges, np.clip(v["window"], 1e-2, None), marker="o", ms=3, label=k,
                        ls="-" if "cylinder r" in k or "plane" in k else "--")
        ax.axhline(DELTA_95, color="k", lw=0.8)
        ax.set(title=f"{res.layout.name}: Delta to the nearest other model (window)",
               xlabel="range of the nearest surface, mm", ylabel="Delta")
        ax.legend(fontsize=6, ncol=2)
    save(fig, "classes")
    return paths


PAGE = ROOT / "docs" / "observability.md"
PAGE_INTRO = (
    "What a layout of proximity sensors can tell about the object in front of it, from "
    "`tools/observability.py`: how well it determines a cylinder's radius and a flat surface's "
    "orientation (the posterior Cramér–Rao bound), and which objects it can tell apart and "
    "from how far. The sections below are written by the tool with `--markdown`; the pictures "
    "by `--plot docs/img`.")


def write_markdown(results: Sequence[LayoutResult], page: Path, window_s: float, e: float,
                   images: Path | None) -> Path:
    from psn_daemon.report_markdown import table, write_section

    parts = [f"Layouts: {', '.join(f'`{r.layout.name}` ({r.layout.m} sensors)' for r in results)}. "
             f"Window {window_s:g} s ({round(window_s * results[0].layout.rate_hz)} frames at the "
             f"board's rate), model error {100 * e:g} % per sensor, reflectance {LAM:g}, the "
             "object centred in front of the palm; range = distance of its nearest surface from "
             "the palm. A dash: no sensor sees the object."]
    for title, header, rows in tables(results):
        parts += ["", f"**{title}.**", "",
                  table(header, rows, align="ll" + "r" * (len(header) - 2))]
    if images is not None:
        rel = Path(".") / images.resolve().relative_to(page.resolve().parent) \
            if images.resolve().is_relative_to(page.resolve().parent) else images
        parts += [""]
        for name, alt in (("radius", "radius sd against range"),
                          ("radius_map", "radius sd over lateral offset and range"),
                          ("plane", "plate orientation sd against range"),
                          ("classes", "Delta of each object to the nearest other model")):
            parts.append(f"![{alt}]({rel.as_posix()}/observability_{name}.png)")
    return write_section(page, "observability_objects", "Object models: size, orientation, classes",
                         "\n".join(parts), page_title="Observability", intro=PAGE_INTRO)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=ROOT / "config" / "psn4.yaml")
    ap.add_argument("--q1", type=float, default=12.0, help="|q1| range, mm")
    ap.add_argument("--q2", type=float, nargs=2, default=(40.0, 150.0), help="q2 range, mm")
    ap.add_argument("--step", type=float, default=2.0, help="grid step, mm")
    ap.add_argument("--objects", action="store_true",
                    help="also the object models: radius, orientation, classes")
    ap.add_argument("--layouts", type=Path, nargs="+", default=None, metavar="YAML",
                    help="configs for the object analysis (default: psn4 and psn8)")
    ap.add_argument("--ranges", type=float, nargs=3, default=(20.0, 100.0, 10.0),
                    metavar=("FROM", "TO", "STEP"), help="ranges of the object analysis, mm")
    ap.add_argument("--window-s", type=float, default=0.5, help="frames averaged, s")
    ap.add_argument("--model-error-rel", type=float, default=0.01,
                    help="relative model error per sensor (the supervisor's model_error_rel)")
    ap.add_argument("--plot", type=Path, default=None, metavar="DIR",
                    help="write the maps as PNGs here (implies --objects)")
    ap.add_argument("--markdown", type=Path, nargs="?", const=PAGE, default=None, metavar="PAGE",
                    help=f"write the tables into this page (default {PAGE.relative_to(ROOT)}; "
                         "implies --objects)")
    a = ap.parse_args(argv)
    if a.window_s <= 0 or not 0.0 <= a.model_error_rel < 1.0 or a.ranges[2] <= 0 \
            or a.ranges[1] < a.ranges[0]:
        ap.error("need --window-s > 0, 0 <= --model-error-rel < 1 and increasing --ranges")
    res = analyse(a.config, a.q1, a.q2[0], a.q2[1], a.step)
    print_position(res, a.config, a.q1, a.q2, a.step)
    if not (a.objects or a.plot or a.markdown):
        return 0
    layouts = a.layouts or [ROOT / "config" / "psn4.yaml", ROOT / "config" / "psn8.yaml"]
    ranges = np.arange(a.ranges[0], a.ranges[1] + 1e-9, a.ranges[2])
    models = _product_models()
    results = [analyse_objects(p, ranges, a.window_s, a.model_error_rel, models) for p in layouts]
    print_objects(results, a.window_s, a.model_error_rel)
    if a.plot is not None:
        for p in plot(results, a.plot):
            print(f"wrote {p}")
    if a.markdown is not None:
        print(f"wrote {write_markdown(results, a.markdown, a.window_s, a.model_error_rel, a.plot)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
