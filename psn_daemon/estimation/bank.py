"""Recognition: a bank of filters, one per candidate object model, under the supervisor. No I/O.

The config's ``object.candidates`` lists the models the object may be
(:mod:`psn_daemon.model.objects`; default: a cylinder of unknown radius, ``cylinder_radius``,
and a flat surface, ``plane``; one entry pins the model). :class:`RecognitionBank` runs one
:class:`~psn_daemon.estimation.supervisor.Supervisor` per candidate, each with its model's
filters and its own acquisition grid (:class:`RadiusGrid`: position x radius; :class:`PlaneGrid`:
distance x orientation; the reflectance profiled out in both, as in
:mod:`~psn_daemon.estimation.acquire`), and combines them.

Why MMAE and not IMM. An IMM assumes the true model switches as a Markov chain and mixes the
filters' states at every step. The object in front of the gripper does not turn from a
cylinder into a plate during a track, and the models' states do not even mean the same thing
(a cylinder's centre against a surface's nearest point; 6 states against 5), so a mixed state
is not defined. Static multiple-model adaptive estimation (MMAE) runs the filters side by side,
unmixed, and weighs them by their innovation likelihood. Its known weakness, a model whose
probability reaches 0 never coming back (after a wrong early lead, or when the object is
swapped), is handled by exponential forgetting of the log-likelihoods (``forget_s``) and a
probability floor (``p_floor``).

The class probability. For model ``k`` with prediction error score ``s_k`` at a sample (its
filter's NIS over the sensors it used, plus ``y^2 / r`` of every sensor whose line of sight
misses its object: a sensor that sees something the model says it cannot see is evidence
against it, as in the supervisor's acquisition; a surface that faces a sensor beyond the angle
law's range, or a cylinder it sees beyond that incidence, is out of the model but not missed,
and is left out), the Gaussian
innovation likelihood of eq. (5) is ``exp(-s_k / 2) / sqrt(det 2 pi S_k)``. The determinants
are left out: once a filter has converged ``S = H P H^T + R`` is ``R`` to within a few per
cent, the same for every model over the same sensors, so they cancel in the ratio. A model
with no running filter (its supervisor in NO_OBJECT or LOST while another tracks) is scored
at the chi-square edge of the sample's degrees of freedom (``chi2(nis_p, dof)``): no better
than a model that barely fits, and not crushed by a sample it sat out. The log-likelihoods
``L_k <- a L_k - s_k / 2`` (``a = exp(-dt / forget_s)``) give ``p_k = exp(L_k) / sum exp(L)``,
each kept above ``p_floor``. The recognised class changes to another model only once that
model's probability passes ``P_SWITCH`` (hysteresis: two models that fit about as well, a
large cylinder and a plate, would otherwise swap the class from sample to sample).

The paper's trace-of-P criterion. A model is a candidate for the reported class only while its
supervisor is TRACKING (and, for a new recognition, has been for one NIS window, with a
probability of at least ``P_RECOGNISE``): its position sigma ``sqrt(P_q1 + P_q2)``, from the
trace of P, is below ``track_sigma_mm`` when it locks, and a model that does not fit has
innovations larger than S says, so the supervisor's fading memory widens its P until the
trace passes ``lost_sigma_mm`` and the lock is dropped.

UNKNOWN. Each model's score is also summed over a window of ``nis_window`` samples and compared
with a chi-square bound (``unknown_scale * chi2(nis_p, dof)``, dof the sensors counted; the
supervisor's ``nis_p``, and a scale below the supervisor's ``nis_scale``: a model that fits has a
windowed NIS of about one per degree of freedom even against the mismatched truth, and the
supervisor's looser band only decides when to drop a lock; a model's window restarts at its
lock, as the supervisor's does). When every model either has its window beyond its bound or
runs no filter, no model fits: the class is UNKNOWN. The reported class is UNKNOWN too
whenever the most probable model is not TRACKING; with UNKNOWN the bank's track state is never
TRACKING (an unrecognised object is not a confident estimate), but ACQUIRING (something is
seen), LOST or NO_OBJECT.

What is published comes from the reported model (or, while nothing is recognised, from the
most probable model with a filter running): the first five states ``[q1, q1_dot, q2, q2_dot,
lambda]`` and their covariance (the position is the cylinder's centre or the surface's nearest
point to G), and the size: a cylinder's radius (mm) with its sigma, or a surface's orientation,
the bearing ``atan2(q1, q2)`` of its nearest point from the palm's normal (rad), with its sigma
(first order through P). Units: mm, s, rad, mV; frame G.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from psn_daemon.config.supervisor import FieldOfView, SupervisorConfig
from psn_daemon.config.types import PsnConfig
from psn_daemon.errors import ConfigError
from psn_daemon.estimation.acquire import GridSearch, Hypothesis
from psn_daemon.estimation.ekf import OUT_OF_MODEL
from psn_daemon.estimation.supervisor import Supervisor, Transition, _Track, chi2_upper
from psn_daemon.messages import ObjectClass, TrackState
from psn_daemon.model.measurement import SensorArray
from psn_daemon.model.objects import MODEL_KINDS, CylinderRadius, object_model
from psn_daemon.model.plane import THETA_MAX_DEG, plane_rows

FloatArray = NDArray[np.float64]
_NAN = math.nan
_TRACKING = TrackState.TRACKING

#: the candidates when the config lists none
DEFAULT_CANDIDATES: tuple[str, ...] = ("cylinder_radius", "plane")
#: the object class each model kind reports
MODEL_CLASS: dict[str, ObjectClass] = {"cylinder": ObjectClass.CYLINDER,
                                       "cylinder_radius": ObjectClass.CYLINDER,
                                       "plane": ObjectClass.PLANE,
                                       "corner": ObjectClass.CORNER}
#: forgetting time of the log-likelihoods, s, and the probability floor
FORGET_S = 0.1
P_FLOOR = 1e-3
#: the windowed NIS bound of UNKNOWN, in chi-square quantiles (the supervisor's nis_p)
UNKNOWN_SCALE = 2.0
#: the probability a model needs to be recognised
P_RECOGNISE = 0.95
#: the probability another model needs to take over a recognised class
P_SWITCH = 0.99
#: radii of the acquisition grid of the estimated-radius model, mm
GRID_RADII_MM: tuple[float, ...] = (15.0, 25.0, 40.0, 60.0)
#: the surface orientations (bearing of the nearest point from the palm's normal) searched,
#: deg, and the step
PLANE_BEARING_DEG: tuple[float, float, float] = (-40.0, 40.0, 4.0)


@dataclass(frozen=True)
class RadiusHypothesis(Hypothesis):
    """A grid start of the estimated-radius model: a :class:`Hypothesis` and its radius, mm."""

    r: float = _NAN


class RadiusGrid:
    """The acquisition grid of the estimated-radius model: one cylinder grid
    (:class:`~psn_daemon.estimation.acquire.GridSearch`) per radius of ``radii`` (mm); the best
    cells over all of them."""

    def __init__(self, arr: SensorArray, fov: FieldOfView | None = None,
                 radii: tuple[float, ...] = GRID_RADII_MM, sin_max: float = 1.0) -> None:
        self.radii = radii
        self.grids = [GridSearch(dataclasses.replace(arr, radius=r), fov, sin_max=sin_max)
                      for r in radii]

    def search(self, y: FloatArray, r: FloatArray, k: int = 3,
               min_separation: float = 12.0) -> list[Hypothesis]:
        """The ``k`` best hypotheses over every radius (distinct positions, as GridSearch)."""
        found = [RadiusHypothesis(q1=h.q1, q2=h.q2, lam=h.lam, cost=h.cost, r=rad)
                 for rad, g in zip(self.radii, self.grids, strict=True)
                 for h in g.search(y, r, k, min_separation)]
        found.sort(key=lambda h: h.cost)
        out: list[Hypothesis] = []
        sep2 = min_separation * min_separation
        for h in found:
            if any((h.q1 - o.q1) ** 2 + (h.q2 - o.q2) ** 2 < sep2 for o in out):
                continue
            out.append(h)
            if len(out) == k:
                break
        return out


class PlaneGrid(GridSearch):
    """The acquisition grid of the flat surface: distance (the field of view's ``q2_range``,
    its ``step``) x orientation (``bearing_deg``: min, max, step of the nearest point's bearing
    from the palm's normal), eq. (1) at lambda = 1 per cell through
    :func:`~psn_daemon.model.plane.plane_rows`; :meth:`GridSearch.search` profiles lambda."""

    def __init__(self, arr: SensorArray, fov: FieldOfView | None = None,
                 bearing_deg: tuple[float, float, float] = PLANE_BEARING_DEG,
                 theta_max_deg: float = THETA_MAX_DEG) -> None:
        self.fov = fov = fov or FieldOfView()
        rho = np.arange(max(fov.q2_range[0], 2.0), fov.q2_range[1] + 1e-9, fov.step)
        lo, hi, step = bearing_deg
        bearing = np.radians(np.arange(lo, hi + 1e-9, step))
        R, B = np.meshgrid(rho, bearing, indexing="ij")
        self.shape = R.shape
        self.q1 = (R * np.sin(B)).ravel()
        self.q2 = (R * np.cos(B)).ravel()
        b = arr.beta
        cos_max = math.cos(math.radians(theta_max_deg))
        g = np.zeros((self.q1.size, arr.m))
        with np.errstate(all="ignore"):
            for i, (q1, q2) in enumerate(zip(self.q1.tolist(), self.q2.tolist(), strict=True)):
                g[i] = plane_rows(q1, q2, 1.0, cos_max, arr.sx, arr.sy, arr.cos_a, arr.sin_a,
                                  b[:, 0], b[:, 1], b[:, 2], b[:, 3]).h
        #: (cells, m): eq. (1) at lambda = 1, 0 where out of the model's domain
        self.g = g


class ModelSupervisor(Supervisor):
    """The supervisor of one candidate model: its config's ``object.model`` is the model, its
    acquisition grid the model's (:class:`RadiusGrid`, :class:`PlaneGrid`, or the cylinder's)."""

    #: no new acquisition while set: another model is recognised (the bank's cost stays that
    #: of the tracking filters; the class does not change during a track)
    hold = False

    def _start_acquisition(self, t: float, y: list[float]) -> None:
        if self.hold:
            self._seen = 0
            return
        super()._start_acquisition(t, y)

    def _derive(self, cfg: PsnConfig, scfg: SupervisorConfig | None) -> None:
        super()._derive(cfg, scfg)
        kind = cfg.object.model
        fov = self.scfg.field_of_view
        if kind == CylinderRadius.kind:
            sin_max = CylinderRadius(theta_max_deg=cfg.object.theta_max_deg).sin_max
            self._grid = RadiusGrid(self._arr, fov,  # type: ignore[assignment]
                                    sin_max=sin_max)
        elif kind == "plane":
            self._grid = PlaneGrid(self._arr, fov, theta_max_deg=cfg.object.theta_max_deg)

    def _start(self, h: Hypothesis, s2: float, v2: float) -> tuple[FloatArray, FloatArray]:
        x, P = super()._start(h, s2, v2)
        if isinstance(h, RadiusHypothesis) and self.n_state == 6:
            # the grid's radius, with the spacing of the grid's radii as its sigma
            model = object_model(self.cfg)
            assert isinstance(model, CylinderRadius)
            P6 = np.zeros((6, 6))
            P6[:5, :5] = P
            P6[5, 5] = 10.0 ** 2
            return np.append(x, model.clamp_radius(h.r)), P6
        return x, P


@dataclass(frozen=True)
class Recognition:
    """What the bank recognises at a sample.

    :param cls: the object class (UNKNOWN unless a model is recognised).
    :param probability: the posterior probability of the most probable model (0..1; NaN
        with no object).
    :param size: a cylinder's radius (mm) or a surface's orientation (rad, the bearing of its
        nearest point from the palm's normal, towards +q1); NaN when UNKNOWN.
    :param size_sigma: its sigma, same unit (0 for a radius the config fixes).
    :param model: the most probable model's kind ("" with no object).
    """

    cls: ObjectClass
    probability: float
    size: float
    size_sigma: float
    model: str


NO_RECOGNITION = Recognition(ObjectClass.UNKNOWN, _NAN, _NAN, _NAN, "")


def candidate_kinds(cfg: PsnConfig) -> tuple[str, ...]:
    """The candidate models a config lists (``object.candidates``; default
    :data:`DEFAULT_CANDIDATES`), checked against the model kinds."""
    kinds = tuple(getattr(cfg.object, "candidates", ()) or DEFAULT_CANDIDATES)
    for k in kinds:
        if k not in MODEL_KINDS:
            raise ValueError(f"unknown candidate object model {k!r}; expected one of "
                             f"{MODEL_KINDS}")
    if len(set(kinds)) != len(kinds):
        raise ValueError(f"object.candidates lists a model twice: {list(kinds)}")
    return kinds


def size_of(kind: str, x: FloatArray, P: FloatArray, fixed_radius: float = _NAN
            ) -> tuple[float, float]:
    """A model's size and its sigma at ``x``, ``P`` (see :class:`Recognition`)."""
    if kind == "cylinder_radius":
        return float(x[5]), math.sqrt(max(float(P[5, 5]), 0.0))
    if kind == "cylinder":
        return fixed_radius, 0.0
    if kind == "corner":
        # the direction from the apex into the object, x[5], rad
        return float(x[5]), math.sqrt(max(float(P[5, 5]), 0.0))
    q1, q2 = float(x[0]), float(x[2])
    rho2 = q1 * q1 + q2 * q2
    if not rho2 > 0.0:
        return _NAN, _NAN
    # bearing b = atan2(q1, q2): db/dq1 = q2 / rho^2, db/dq2 = -q1 / rho^2
    j1, j2 = q2 / rho2, -q1 / rho2
    var = j1 * j1 * P[0, 0] + 2.0 * j1 * j2 * P[0, 2] + j2 * j2 * P[2, 2]
    return math.atan2(q1, q2), math.sqrt(max(float(var), 0.0))


class RecognitionBank:
    """One :class:`ModelSupervisor` per candidate model, combined (module docstring).

    :param cfg: the loaded config; its ``object.candidates`` names the models (the object
        section's other keys parameterise them).
    :param scfg: the supervisor's thresholds (default: the config's ``supervisor:`` section).
    :param use_x0: try ``cfg.filter.x0`` as one of each acquisition's starts.
    :param candidates: the models, overriding the config's list.
    """

    def __init__(self, cfg: PsnConfig, scfg: SupervisorConfig | None = None, *,
                 use_x0: bool = True, candidates: tuple[str, ...] | None = None,
                 forget_s: float = FORGET_S, p_floor: float = P_FLOOR,
                 unknown_scale: float = UNKNOWN_SCALE) -> None:
        self.kinds = kinds = candidates or candidate_kinds(cfg)
        if not 0.0 < p_floor < 1.0 / len(kinds):
            raise ValueError(f"p_floor must be in (0, 1/{len(kinds)}), got {p_floor}")
        if not forget_s > 0.0:
            raise ValueError(f"forget_s must be > 0 s, got {forget_s}")
        self.cfg = cfg
        self.m = len(cfg.sensors)
        self._unknown_scale = unknown_scale
        self.sups = [ModelSupervisor(self._model_cfg(cfg, k), scfg, use_x0=use_x0)
                     for k in kinds]
        self.classes = tuple(MODEL_CLASS.get(k, ObjectClass.UNKNOWN) for k in kinds)
        self._decay = math.exp(-1.0 / (cfg.filter.rate_hz * forget_s))
        self._log_floor = math.log(p_floor)
        self._inv_r = [1.0 / v for v in cfg.r_diag().tolist()]
        #: the sensor faces and lines of sight (for the plane's and the estimated-radius
        #: cylinder's misses) and those two models' supervisors, if any
        self._sensor_lines(cfg)
        self._plane = next((s for k, s in zip(kinds, self.sups, strict=True) if k == "plane"),
                           None)
        self._cylr = next((s for k, s in zip(kinds, self.sups, strict=True)
                           if k == CylinderRadius.kind), None)
        self._reset_window()
        self.events: list[Transition] = []
        self.state = TrackState.NO_OBJECT
        self.t_state = _NAN
        self.t = _NAN
        n = len(kinds)
        #: log-likelihoods (max 0) and probabilities per candidate
        self.loglik = [0.0] * n
        self.prob = [1.0 / n] * n
        #: the candidate published (index into kinds; -1 with nothing) and the recognised one
        self.best = -1
        self.recognised = -1
        #: samples at which no model fitted (every window beyond its bound)
        self.no_fit = 0
        self.unknown = False

    @staticmethod
    def _model_cfg(cfg: PsnConfig, kind: str) -> PsnConfig:
        return dataclasses.replace(cfg, object=dataclasses.replace(cfg.object, model=kind))

    def _reset_window(self) -> None:
        sup0 = self.sups[0]
        w = sup0.scfg.nis_window
        n = len(self.sups)
        self._ring = [[0.0] * w for _ in range(n)]
        self._dring = [[0] * w for _ in range(n)]
        self._wsum = [0.0] * n
        self._wdof = [0] * n
        self._wi = 0
        #: per model: samples in its window (it restarts at the model's lock) and whether
        #: its supervisor was TRACKING at the last sample
        self._wn = [0] * n
        self._was = [False] * n
        sc = sup0.scfg
        #: samples a model's lock must have lasted before it is recognised
        self._confirm = w
        self._bound = [self._unknown_scale * chi2_upper(k, sc.nis_p)
                       for k in range(w * self.m + 1)]
        #: one sample's score at the chi-square bound, by its degrees of freedom
        self._edge = [chi2_upper(k, sc.nis_p) if k else 0.0 for k in range(self.m + 1)]

    # -- public ---------------------------------------------------------------------------------

    def reconfigure(self, cfg: PsnConfig) -> None:
        """A re-read config (same sensors and candidates): each supervisor takes it.

        :raises ConfigError: ``cfg`` lists other candidates (the bank's supervisors are built
            from them).
        """
        if candidate_kinds(cfg) != self.kinds:
            raise ConfigError(f"the candidates changed (from {', '.join(self.kinds)} to "
                              f"{', '.join(candidate_kinds(cfg))}); that needs a restart",
                              key="object.candidates")
        self.cfg = cfg
        self._inv_r = [1.0 / v for v in cfg.r_diag().tolist()]
        self._sensor_lines(cfg)
        for k, s in zip(self.kinds, self.sups, strict=True):
            s.reconfigure(self._model_cfg(cfg, k))
        self._reset_window()

    def restart(self, t: float, reason: str) -> None:
        """Every supervisor restarts (see :meth:`Supervisor.restart`); NO_OBJECT."""
        for s in self.sups:
            s.restart(t, reason)
        n = len(self.sups)
        self.loglik = [0.0] * n
        self.prob = [1.0 / n] * n
        self._reset_window()
        self._go(t, TrackState.NO_OBJECT, reason)
        self.best = self.recognised = -1

    @property
    def scfg(self) -> SupervisorConfig:
        return self.sups[0].scfg

    @property
    def sup(self) -> Supervisor | None:
        """The supervisor published (None with nothing to publish)."""
        return self.sups[self.best] if self.best >= 0 else None

    @property
    def track(self) -> _Track | None:
        """The published supervisor's stepped hypothesis (see :attr:`Supervisor.track`)."""
        s = self.sup
        return s.track if s is not None else None

    @property
    def stuck(self) -> list[bool]:
        return self.sups[0].stuck

    @property
    def n_present(self) -> int:
        return max(s.n_present for s in self.sups)

    @property
    def acquisitions(self) -> int:
        return sum(s.acquisitions for s in self.sups)

    @property
    def reacquisitions(self) -> int:
        return sum(s.reacquisitions for s in self.sups)

    @property
    def diverged(self) -> int:
        return sum(s.diverged for s in self.sups)

    @property
    def nis_avg(self) -> float:
        """The published supervisor's running NIS average (NaN with none)."""
        s = self.sup
        return s.nis_avg if s is not None else _NAN

    @property
    def dof_avg(self) -> float:
        s = self.sup
        return s.dof_avg if s is not None else _NAN

    @property
    def tracked(self) -> int:
        """Samples since the recognised model's lock (0 with none)."""
        return self.sups[self.recognised].tracked if self.recognised >= 0 else 0

    def time_in_state(self) -> float:
        """Seconds since the bank's last transition (NaN before the first sample)."""
        return self.t - self.t_state if self.t_state == self.t_state else _NAN

    def published(self) -> tuple[FloatArray, FloatArray]:
        """The published model's state and covariance, its first five states (new arrays;
        NaN with nothing to publish)."""
        s = self.sup
        if s is None:
            return np.full(5, _NAN), np.full((5, 5), _NAN)
        x, P = s.published()
        return x[:5], P[:5, :5].copy()

    def published_diag(self) -> tuple[float, ...]:
        """:meth:`published` as ten Python floats (``x``, then ``diag(P)``)."""
        s = self.sup
        if s is None:
            return (_NAN,) * 10
        d = s.published_diag()
        n = s.n_state
        return (*d[:5], *d[n:n + 5])

    def recognition(self) -> Recognition:
        """The class, its probability and the size at the last sample."""
        if self.best < 0:
            return NO_RECOGNITION
        if self.recognised < 0:
            return Recognition(ObjectClass.UNKNOWN, self.prob[self.best], _NAN, _NAN,
                               self.kinds[self.best])
        return self.recognition_at(*self.sups[self.best].published())

    def recognition_at(self, x: FloatArray, P: FloatArray) -> Recognition:
        """:meth:`recognition` with the published model's full state ``x`` and covariance
        ``P`` (its own length) given, as :func:`recognise` has them."""
        b = self.best
        if b < 0:
            return NO_RECOGNITION
        kind = self.kinds[b]
        p = self.prob[b]
        if self.recognised < 0:
            return Recognition(ObjectClass.UNKNOWN, p, _NAN, _NAN, kind)
        size, sig = size_of(kind, x, P, self.cfg.object.radius)
        return Recognition(self.classes[b], p, size, sig, kind)

    # -- stepping -------------------------------------------------------------------------------

    def step(self, t: float, y: FloatArray | list[float]) -> TrackState:
        """One frame (board time ``t`` s, calibrated signals ``y`` mV, NaN missing) through
        every candidate's supervisor; returns the bank's track state."""
        self.t = t
        if self.t_state != self.t_state:
            self.t_state = t
        yl = y.tolist() if isinstance(y, np.ndarray) else list(y)
        sups = self.sups
        for s in sups:
            s.step(t, yl)
        y2r: list[float] | None = None
        scores = []
        dofs = []
        for s in sups:
            tr = s.track
            if tr is None:
                # no filter runs: scored as a model at the edge of consistency (see the
                # module docstring), over the sensors with a sample
                dof = sum(1 for v in yl if v == v)
                scores.append(self._edge[dof])
                dofs.append(dof)
                continue
            o = tr.out
            sc = o.nis if o.n_used else 0.0
            dof = o.n_used
            if o.n_out_of_model:
                if y2r is None:
                    y2r = [0.0 if v != v else v * v * w for v, w in zip(yl, self._inv_r,
                                                                        strict=True)]
                st = o.status.tolist()
                miss = [c == OUT_OF_MODEL for c in st]
                if s is self._plane:
                    # a surface facing the sensor beyond the angle law's range is out of model
                    # but not a miss: the model does not say it sees nothing
                    xt = tr.ekf.x_tuple
                    miss = [f and xt[0] * ca + xt[2] * sa <= 0.0
                            for f, ca, sa in zip(miss, self._ca, self._sa, strict=True)]
                elif s is self._cylr:
                    # likewise a cylinder seen at grazing incidence, beyond theta_max: a miss
                    # only where the line of sight passes the circle, |u| >= r (eq. (2))
                    xt = tr.ekf.x_tuple
                    q1, q2, rad = xt[0], xt[2], xt[5]
                    miss = [f and not abs(ca * (q2 - sy) - sa * (q1 - sx)) < rad
                            for f, sx, sy, ca, sa in zip(miss, self._sx, self._sy, self._ca,
                                                         self._sa, strict=True)]
                sc += sum(v for v, f in zip(y2r, miss, strict=True) if f)
                dof += sum(miss)
            scores.append(sc)
            dofs.append(dof)
        self._likelihood(scores)
        self._window(scores, dofs)
        self._decide(t)
        return self.state

    def _sensor_lines(self, cfg: PsnConfig) -> None:
        """The sensor faces (mm, G) and lines of sight the misses are judged by."""
        self._sx = [v.x for v in cfg.sensors]
        self._sy = [v.y for v in cfg.sensors]
        self._ca = [math.cos(v.alpha) for v in cfg.sensors]
        self._sa = [math.sin(v.alpha) for v in cfg.sensors]

    def _likelihood(self, scores: list[float]) -> None:
        """MMAE's log-likelihoods with forgetting and the floor; the probabilities."""
        a = self._decay
        L = [a * v - 0.5 * s for v, s in zip(self.loglik, scores, strict=True)]
        top = max(L)
        if top != top:              # a NaN score: keep the last probabilities
            return
        fl = self._log_floor
        L = [max(v - top, fl) for v in L]
        e = [math.exp(v) for v in L]
        tot = sum(e)
        self.loglik = L
        self.prob = [v / tot for v in e]

    def _window(self, scores: list[float], dofs: list[int]) -> None:
        """Each model's score over the last ``nis_window`` samples against its chi-square
        bound; ``unknown`` when every model is beyond it."""
        i = self._wi
        over = 0
        bound = self._bound
        sups = self.sups
        w = len(self._ring[0])
        wn, was = self._wn, self._was
        for k, (sc, dof) in enumerate(zip(scores, dofs, strict=True)):
            ring, dring = self._ring[k], self._dring[k]
            trk = sups[k].state is _TRACKING
            if trk and not was[k]:
                # a new lock: the window restarts with it, as the supervisor's own does (the
                # samples of the search before it say nothing of the fit)
                ring[:] = [0.0] * w
                dring[:] = [0] * w
                self._wsum[k] = 0.0
                self._wdof[k] = 0
                wn[k] = 0
            was[k] = trk
            self._wsum[k] += sc - ring[i]
            self._wdof[k] += dof - dring[i]
            ring[i] = sc
            dring[i] = dof
            wn[k] += 1
            if sups[k].track is None:
                over += 1           # a model with no running filter does not fit either
            elif wn[k] >= w:
                d = min(self._wdof[k], len(bound) - 1)
                if d > 0 and self._wsum[k] > bound[d]:
                    over += 1
        self._wi = i + 1 if i + 1 < w else 0
        self.unknown = over == len(scores)
        if self.unknown:
            self.no_fit += 1

    def _decide(self, t: float) -> None:
        """The published model, the recognised one and the bank's track state."""
        sups = self.sups
        prob = self.prob
        order = sorted(range(len(sups)), key=lambda k: -prob[k])
        top = order[0]
        running = [k for k in order if sups[k].track is not None]
        cur = self.recognised
        if (cur >= 0 and cur != top and sups[cur].state is _TRACKING
                and prob[top] < P_SWITCH):
            top = cur             # hysteresis: a recognised class changes on a clear lead only
        st = sups[top]
        # a new recognition waits until the model's lock has filled one NIS window
        rec = top if (st.state is _TRACKING and not self.unknown and (
            top == cur or (st.tracked >= self._confirm and prob[top] >= P_RECOGNISE))) else -1
        if rec >= 0:
            best, new = rec, _TRACKING
        elif running:
            best, new = running[0], TrackState.ACQUIRING
        else:
            lost = [k for k in order if sups[k].state == TrackState.LOST]
            if lost:
                best, new = lost[0], TrackState.LOST
            elif self.state == TrackState.ACQUIRING and any(
                    s.n_present >= s.scfg.min_sensors for s in sups):
                # an undecided acquisition starting over: the object is still seen (nothing
                # to publish for this sample), not gone
                best, new = -1, TrackState.ACQUIRING
            else:
                best, new = -1, TrackState.NO_OBJECT
        self.best = best
        for k, s in enumerate(sups):
            s.hold = rec >= 0 and k != rec
        if rec != self.recognised:
            self.recognised = rec
            if rec >= 0:
                self._go(t, new, f"recognised {self.kinds[rec]} (p {prob[rec]:.2f})")
                return
        if new != self.state:
            if self.unknown and new == TrackState.ACQUIRING:
                reason = "no model fits: UNKNOWN"
            elif best >= 0:
                reason = f"{self.kinds[best]}: {sups[best].events[-1].reason}" \
                    if sups[best].events else self.kinds[best]
            else:
                reason = "no candidate sees an object"
            self._go(t, new, reason)

    def _go(self, t: float, new: TrackState, reason: str, level: str = "INFO") -> None:
        if new == self.state and new != _TRACKING:
            return
        if new == TrackState.LOST and self.state == _TRACKING:
            level = "WARN"
        self.events.append(Transition(t=t, old=self.state, new=new, reason=reason, level=level))
        if new != self.state:
            self.t_state = t
        self.state = new


def pinned_recognition(state: TrackState, kind: str, x: FloatArray, P: FloatArray,
                       fixed_radius: float) -> Recognition:
    """The recognition of a pinned model (one supervisor, no bank) at a published ``x``,
    ``P`` (its own state length): its class with probability 1 while TRACKING, else
    UNKNOWN (see :class:`Recognition`)."""
    if state is not _TRACKING:
        return NO_RECOGNITION if state is TrackState.NO_OBJECT else \
            Recognition(ObjectClass.UNKNOWN, _NAN, _NAN, _NAN, kind)
    size, sig = size_of(kind, x, P, fixed_radius)
    return Recognition(MODEL_CLASS.get(kind, ObjectClass.UNKNOWN), 1.0, size, sig, kind)


def make_supervisor(cfg: PsnConfig, scfg: SupervisorConfig | None = None, *,
                    use_x0: bool = True) -> Supervisor | RecognitionBank:
    """A :class:`RecognitionBank` when the config lists candidates (``object.candidates``),
    else the pinned model's supervisor (:class:`ModelSupervisor`, with the model's own
    acquisition grid; the paper's cylinder's is the plain :class:`Supervisor`)."""
    if getattr(cfg.object, "candidates", ()):
        return RecognitionBank(cfg, scfg, use_x0=use_x0)
    if cfg.object.model == "cylinder":
        return Supervisor(cfg, scfg, use_x0=use_x0)
    return ModelSupervisor(cfg, scfg, use_x0=use_x0)


def recognise(sup: Supervisor | RecognitionBank) -> tuple[FloatArray, FloatArray, Recognition]:
    """What to publish for the last sample, from a bank or a pinned supervisor: the state's
    first five entries ``[q1, q1_dot, q2, q2_dot, lambda]``, their covariance (new arrays) and
    the recognition."""
    if isinstance(sup, RecognitionBank):
        s = sup.sup
        if s is None:
            return np.full(5, _NAN), np.full((5, 5), _NAN), NO_RECOGNITION
        x, P = s.published()
        return x[:5].copy(), P[:5, :5].copy(), sup.recognition_at(x, P)
    x, P = sup.published()
    obj = sup.cfg.object
    rec = pinned_recognition(sup.state, obj.model, x, P, obj.radius)
    if len(x) > 5:
        x, P = x[:5].copy(), P[:5, :5].copy()
    return x, P, rec


def row_functions(sup: Supervisor | RecognitionBank
                  ) -> tuple[Callable[[], tuple[float, ...]], Callable[[], tuple[float, ...]]]:
    """Two callables for an offline row at the last sample: the published state's five
    entries and their variances as ten Python floats (as :meth:`Supervisor.published_diag`),
    and ``(object_class, object_p, size, size_sigma)`` as floats (see :class:`Recognition`).
    The pinned cylinder of fixed radius needs no arrays for the second."""
    if isinstance(sup, RecognitionBank):
        def rec_bank() -> tuple[float, ...]:
            r = sup.recognition()
            return (float(r.cls), r.probability, r.size, r.size_sigma)
        return sup.published_diag, rec_bank
    obj = sup.cfg.object
    n = sup.n_state
    diag = sup.published_diag
    if n == 5:
        row = diag
    else:
        def row() -> tuple[float, ...]:
            d = diag()
            return (*d[:5], *d[n:n + 5])
    if obj.model == "cylinder":
        cls = float(ObjectClass.CYLINDER)
        on = (cls, 1.0, obj.radius, 0.0)
        gone = (0.0, _NAN, _NAN, _NAN)

        def rec_fixed() -> tuple[float, ...]:
            st = sup.state
            if st is _TRACKING:
                return on
            return gone if st is TrackState.NO_OBJECT else (0.0, _NAN, _NAN, _NAN)
        return row, rec_fixed

    def rec_pinned() -> tuple[float, ...]:
        x, P = sup.published()
        r = pinned_recognition(sup.state, obj.model, x, P, obj.radius)
        return (float(r.cls), r.probability, r.size, r.size_sigma)
    return row, rec_pinned
