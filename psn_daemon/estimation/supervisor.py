"""The supervisory level over the EKF: is an object there, start from nothing, say when a track
is lost. No I/O.

The paper's EKF, eqs. (3)-(5), assumes an object in front of the sensors and a start near it.
:class:`Supervisor` wraps it with a track state, decided from the data:

``NO_OBJECT``
    Fewer than ``min_sensors`` sensors see anything. No filter runs; the published state is
    NaN. Each sensor's baseline (ambient light's residual after the demodulator) is learned here.
``ACQUIRING``
    Enough sensors see something. A grid over the field of view with the reflectance profiled
    out (:mod:`~psn_daemon.estimation.acquire`) gives the best few starts (plus ``filter.x0``
    where the config gives one, and the last lock after a loss); one EKF runs from each, side
    by side, scored by the prediction error of every sensor (the NIS over the sensors in the
    model's domain, ``y^2 / r`` for those whose line of sight misses the object). This is a
    multi-start filter: a Gaussian sum whose components never mix, pruned by likelihood ratio,
    because J has a few well-separated basins (q2 against lambda, mirrored q1) and a handful of
    starts covers them at a few filter steps each. The published state is the best one's.
``TRACKING``
    One hypothesis dominates (its score leads every other's by ``dominance``, a likelihood
    ratio of ``exp(dominance / 2)``), its position sigma (from the trace of P, the paper's
    proposed monitor) is below ``track_sigma_mm``, its windowed NIS is consistent and, while it
    moves in range, its reflectance has settled (within :data:`LAMBDA_SETTLED` of its recent
    average).
``LOST``
    While tracking, the signals fell to the noise floor, no sensor was in the model's domain,
    the windowed NIS left its chi-square band or P's trace grew: the filter stops (it would
    otherwise coast outwards at its last velocity) and the last lock is published with its
    age. Signals that return start an acquisition that also tries the last lock;
    ``no_object_after_s`` of silence gives NO_OBJECT.

Per sensor, "sees" means its signal, averaged over ``presence_window`` samples, exceeds its
baseline by ``presence_sigma`` noise sigmas. Baselines fall freely but rise by at most
:data:`BASELINE_RISE_MV_S`, so that a slowly approaching object is not absorbed into them. A
sensor whose reading does not change for ``stuck_after`` samples in a row while another's does
(impossible with real noise and a 12-bit ADC) is stuck: it is ignored for presence and handed
to the filter as missing.

Every transition is a :class:`Transition` with its reason, collected in :attr:`Supervisor.events`
for the caller to publish. Units: mm, s, mV; frame G.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from operator import itemgetter

import numpy as np
from numpy.typing import NDArray

from psn_daemon.config.supervisor import SupervisorConfig
from psn_daemon.config.types import PsnConfig
from psn_daemon.estimation.acquire import GridSearch, Hypothesis
from psn_daemon.estimation.ekf import OUT_OF_MODEL, StepOut
from psn_daemon.estimation.fast_ekf import FastEkf
from psn_daemon.messages import TrackState
from psn_daemon.model.measurement import SensorArray, measure
from psn_daemon.model.objects import object_model

FloatArray = NDArray[np.float64]
_NAN = math.nan
#: EWMA weight of the running NIS average (about the last 200 samples)
_NIS_ALPHA = 1.0 / 200.0
_TRACKING = TrackState.TRACKING
_ACQUIRING = TrackState.ACQUIRING
_LOST = TrackState.LOST
_NO_OBJECT = TrackState.NO_OBJECT
#: fastest rise of a baseline learned in NO_OBJECT, mV/s: ambient light's residual drifts by
#: far less (a steady change of the room's light, times the demodulator's rejection), an object
#: that comes into a line of sight raises its signal by several mV within a second
BASELINE_RISE_MV_S = 1.0
#: EWMA weight of a hypothesis's averaged reflectance (about the last 50 samples)
_LAM_ALPHA = 0.02
#: a hypothesis moving in range (its lag, ``lag_s`` times its range speed, above
#: ``track_sigma_mm``) locks only once its reflectance is within this share of that average: a
#: constant-velocity filter that lags a braking object along the range hides the lag in
#: lambda (q2 against lambda), where the innovations do not show it, and walks lambda back
#: for as long as the lag lasts
LAMBDA_SETTLED = 0.05
#: ``v -> 0.0 + v`` (``v + 0.0``: IEEE addition commutes, signed zeros included) in C
_PLUS_ZERO = (0.0).__add__


@dataclass(frozen=True)
class Transition:
    """A change of track state at board time ``t`` (s), with why, and how loud it is
    (``INFO``; ``WARN`` when a lock is lost; ``ERROR`` when a filter diverged)."""

    t: float
    old: TrackState
    new: TrackState
    reason: str
    level: str = "INFO"


def chi2_upper(dof: float, p: float) -> float:
    """The chi-square quantile at ``p`` for ``dof`` degrees of freedom (Wilson-Hilferty).

    Within 1.5 % of the exact quantile for dof >= 10 and p <= 0.9999, which is all the windowed
    NIS needs, at the cost of a few float operations (no scipy in the loop).
    """
    if dof <= 0:
        return math.inf
    z = _norm_ppf(p)
    a = 2.0 / (9.0 * dof)
    return dof * (1.0 - a + z * math.sqrt(a)) ** 3


def _norm_ppf(p: float) -> float:
    """The standard normal quantile (Acklam's rational approximation, |error| < 1.2e-9)."""
    a = (-3.969683028665376e01, 2.209460984245205e02, -2.759285104469687e02,
         1.383577518672690e02, -3.066479806614716e01, 2.506628277459239e00)
    b = (-5.447609879822406e01, 1.615858368580409e02, -1.556989798598866e02,
         6.680131188771972e01, -1.328068155288572e01)
    c = (-7.784894002430293e-03, -3.223964580411365e-01, -2.400758277161838e00,
         -2.549732539343734e00, 4.374664141464968e00, 2.938163982698783e00)
    d = (7.784695709041462e-03, 3.224671290700398e-01, 2.445134137142996e00,
         3.754408661907416e00)
    if not 0.0 < p < 1.0:
        raise ValueError(f"probability must be in (0, 1), got {p}")
    if p > 1.0 - 0.02425:
        q = math.sqrt(-2.0 * math.log(1.0 - p))
        return -(((((c[0] * q + c[1]) * q + c[2]) * q + c[3]) * q + c[4]) * q + c[5]) / \
            ((((d[0] * q + d[1]) * q + d[2]) * q + d[3]) * q + 1.0)
    if p < 0.02425:
        return -_norm_ppf(1.0 - p)
    q = p - 0.5
    s = q * q
    return (((((a[0] * s + a[1]) * s + a[2]) * s + a[3]) * s + a[4]) * s + a[5]) * q / \
        (((((b[0] * s + b[1]) * s + b[2]) * s + b[3]) * s + b[4]) * s + 1.0)


class _Track:
    """One hypothesis: an EKF, its reusable step output and its running score."""

    __slots__ = ("ekf", "i22", "lam_avg", "model_at", "model_c", "nis_dof", "out", "p_diag",
                 "p_views", "score", "steps")

    def __init__(self, cfg: PsnConfig, x0: FloatArray, P0: FloatArray) -> None:
        self.ekf = FastEkf(cfg)
        self.ekf.reset(x0=x0, P0=P0)
        n = self.ekf.n_state
        self.out = StepOut(len(cfg.sensors), n_state=n)
        self._index(n)
        #: what a fade scales out.P by: its first four rows (a contiguous view), then every
        #: row by the factors (f, f, f, f, 1, ...), which scale the first four columns (a
        #: strided view of them costs numpy more)
        self.p_views = (self.out.P[:4], np.ones(n))
        self.score = 0.0
        self.steps = 0
        #: EWMA of the reflectance x[4] over the steps (NaN before the first)
        self.lam_avg = math.nan
        #: EWMA of NIS per degree of freedom (about the last 10 samples; 1 when consistent)
        self.nis_dof = math.nan
        #: the model-error covariance of the position (see Supervisor._model_cov) and when
        self.model_at = -math.inf
        self.model_c = (0.0, 0.0, 0.0)

    def _index(self, n: int) -> None:
        """Where the filter's packed P (upper triangle row by row, :attr:`FastEkf.p_tuple`)
        holds what the checks read, for an ``n``-state model."""
        d = _packed_diag(n)
        #: P[2,2] (9 of 15; 11 of 21 for a 6-state model)
        self.i22 = d[2]
        #: P's diagonal, as a tuple from the packed P (0, 5, 9, 12, 14 of 15; 0, 6, 11, 15,
        #: 18, 20 of 21)
        self.p_diag = itemgetter(*d)

    def rebuild(self, cfg: PsnConfig) -> None:
        """A new filter from ``cfg`` continuing from this one's x, P, time and counters."""
        old = self.ekf
        self.ekf = FastEkf(cfg)
        self.ekf.reset(x0=old.x, P0=old.P)
        self._index(self.ekf.n_state)
        self.ekf.t = old.t
        for name in ("n_out_of_model", "n_gated", "n_steps", "n_rejected", "n_resets"):
            setattr(self.ekf, name, getattr(old, name))

    def step(self, t: float, y: FloatArray | list[float], y2r: list[float]) -> StepOut:
        o = self.ekf.step_into(t, y, self.out)
        s = o.nis if o.n_used else 0.0
        if o.n_out_of_model:
            st = o.status.tolist()
            s += sum(v for v, c in zip(y2r, st, strict=True) if c == OUT_OF_MODEL)
        self.score += s
        self.steps += 1
        if o.n_used:
            r = o.nis / o.n_used
            self.nis_dof = r if self.nis_dof != self.nis_dof else self.nis_dof + 0.2 * (r - self.nis_dof)
        lam = self.ekf.x_tuple[4]
        a = self.lam_avg
        self.lam_avg = lam if a != a else a + _LAM_ALPHA * (lam - a)
        return o

    def settled(self) -> bool:
        """Whether the reflectance has stopped moving (see :data:`LAMBDA_SETTLED`)."""
        lam = self.ekf.x_tuple[4]
        return abs(lam - self.lam_avg) <= LAMBDA_SETTLED * abs(lam)

    def position_sigma(self) -> float:
        """sqrt(P_q1 + P_q2) of the filter's own covariance, mm."""
        p = self.ekf.p_tuple
        return math.sqrt(max(p[0] + p[self.i22], 0.0))


class Supervisor:
    """Track state over the EKF (see the module docstring).

    :param cfg: the loaded config: sensors, filter tuning (its ``x0`` is an optional prior).
    :param scfg: the supervisor's thresholds (default: the config's ``supervisor:`` section).
    :param use_x0: try ``cfg.filter.x0`` as one of the acquisition's starts.
    """

    def __init__(self, cfg: PsnConfig, scfg: SupervisorConfig | None = None, *,
                 use_x0: bool = True) -> None:
        self.m = m = len(cfg.sensors)
        self._use_x0 = use_x0
        self._derive(cfg, scfg)
        self.events: list[Transition] = []
        self.state = TrackState.NO_OBJECT
        self.t_state = _NAN
        self.t = _NAN
        self.n_present = 0
        self.reacquisitions = 0
        #: acquisitions started (each starts new filters: the estimate's REINIT)
        self.acquisitions = 0
        #: samples since the last lock; EWMAs of the NIS and of the sensors used while
        #: tracking, after ``nis_burn_in`` samples (NaN before): consistent when they agree
        self.tracked = 0
        self.nis_avg = _NAN
        self.dof_avg = _NAN
        #: samples at which a track's covariance was widened (see :meth:`_fade`)
        self.fades = 0
        #: common-mode steps taken into the baselines (see :meth:`_presence`)
        self.common_mode_steps = 0
        #: acquisitions abandoned in a row without a lock (see :meth:`_presence`)
        self._abandons = 0
        self._samples = 0
        #: samples since any sensor's reading last changed
        self._quiet = 0
        self.diverged = 0
        self.baseline = [0.0] * m
        self._avg = [0.0] * m
        self._last = [_NAN] * m
        self._same = [0] * m
        self.stuck = [False] * m
        #: sample number of each sensor's last one-sample step (see :meth:`_presence`)
        self._onset = [-(1 << 30)] * m
        self._restart_state()

    # -- public ---------------------------------------------------------------------------------

    def _derive(self, cfg: PsnConfig, scfg: SupervisorConfig | None) -> None:
        """Everything that follows from the config and the thresholds (``scfg`` None: the
        config's ``supervisor:`` section, else the defaults)."""
        self.cfg = cfg
        #: the state's length (5; 6 for the estimated-radius model) and what published() adds
        #: to P: only (0,0), (0,2), (2,0), (2,2) are ever non-zero; set through the flat view
        #: (indices 0, 2, 2n, 2n + 2)
        self.n_state = n = cfg.object.n_state
        if getattr(self, "_pub_add", np.zeros(0)).shape != (n, n):
            self._pub_add = np.zeros((n, n))
            self._pub_flat = self._pub_add.reshape(n * n)
            self._pub_c1 = 0.0
        #: the model's h for _model_cov: the paper's cylinder through measure(), any other
        #: model through its own
        self._model_measure = measure if cfg.object.model == "cylinder" else \
            object_model(cfg).measure
        if scfg is None:
            scfg = cfg.sections.get("supervisor") or SupervisorConfig()
        self.scfg = scfg
        self.r = cfg.r_diag()
        self._sigma = [math.sqrt(v) for v in self.r.tolist()]
        self._inv_r = [1.0 / v for v in self.r.tolist()]
        self._thr = [scfg.presence_sigma * s for s in self._sigma]
        self._arr = SensorArray.from_config(cfg)
        self._grid = GridSearch(self._arr, scfg.field_of_view)
        self._floor2 = scfg.model_error_mm * scfg.model_error_mm
        #: what published() reads each sample: lag_s, the floor's variance and the flat index
        #: of P[2,2] (that of P[2,0] is 2 less)
        self._pub_k = (scfg.lag_s, self._floor2, 2 * n + 2)
        self._lost_sig2 = scfg.lost_sigma_mm * scfg.lost_sigma_mm
        self._alpha = 2.0 / (scfg.presence_window + 1.0)
        self._stuck_after = scfg.stuck_after
        #: samples after a one-sample step within which a threshold crossing is that step's
        self._onset_window = scfg.presence_window + 1
        self._beta = 1.0 / max(scfg.baseline_tau_s * cfg.filter.rate_hz, 1.0)
        #: BASELINE_RISE_MV_S per sample, mV
        self._rise = BASELINE_RISE_MV_S / cfg.filter.rate_hz
        #: chi-square bound of the windowed NIS by its degrees of freedom (all that can occur)
        self._nis_bound = [scfg.nis_scale * chi2_upper(k, scfg.nis_p)
                           for k in range(scfg.nis_window * self.m + 1)]
        # What a TRACKING frame reads, in one tuple (one lookup per frame, not one per key).
        self._trk_k = (scfg.min_sensors, scfg.min_used, scfg.lost_after, scfg.fade_nis_dof,
                       scfg.nis_burn_in, scfg.track_range_mm + scfg.lost_sigma_mm,
                       self._lost_sig2)

    def reconfigure(self, cfg: PsnConfig) -> None:
        """Take a re-read config (same sensors; new poses, calibration, noise, object, tuning
        or ``supervisor:`` thresholds) without losing the state: every running filter is
        rebuilt from ``cfg`` and continues from its own x, P and time."""
        window = self.scfg.nis_window
        self._derive(cfg, None)
        if self.scfg.nis_window != window:
            self._reset_nis()          # a window of another length starts empty
        for h in self._hyps:
            h.rebuild(cfg)

    def restart(self, t: float, reason: str) -> None:
        """Drop every track and hypothesis (new board, reboot, gap in time): NO_OBJECT, and
        an acquisition starts again from the data. The baseline and stuck flags are kept."""
        seen = (self.scfg.confirm if self.state in (TrackState.ACQUIRING, TrackState.TRACKING)
                else self._seen)
        self._restart_state()
        # an object seen all along is searched for again at once, not after a new `confirm`
        self._seen = seen
        if self.state != TrackState.NO_OBJECT:
            self._go(t, TrackState.NO_OBJECT, reason)

    @property
    def track(self) -> _Track | None:
        """The hypothesis that stepped on the last sample and is published: the best one
        while ACQUIRING, the track while TRACKING; None in NO_OBJECT and LOST."""
        st = self.state
        return self._best if st is _TRACKING or st is _ACQUIRING else None

    def published(self) -> tuple[FloatArray, FloatArray]:
        """The state and covariance to publish for the last sample (new arrays).

        ACQUIRING and TRACKING: the stepped filter's, with the model's error floor
        (``model_error_mm``), the error a relative model error makes there
        (``model_error_rel``, :meth:`_model_cov`) and the lag at the estimated speed
        (``lag_s``) added to the position covariance; LOST: the last lock, frozen: what
        was published at the last clean sample before the evidence of the loss began (NaN
        when there is none finite); NO_OBJECT: NaN.
        """
        st = self.state
        if st is _TRACKING or st is _ACQUIRING:
            tr = self._best
            assert tr is not None
            xt = tr.ekf.x_tuple
            # _model_cov's cache, checked here (a frame in 50 ms of board time recomputes it)
            c = tr.model_c if self.t - tr.model_at < 0.05 else self._model_cov(tr, xt)
            lag, floor2, i22 = self._pub_k
            add = self._pub_flat
            add[0] = floor2 + (lag * xt[1]) ** 2 + c[0]
            add[i22] = floor2 + (lag * xt[3]) ** 2 + c[2]
            if c[1] != self._pub_c1:
                self._pub_c1 = add[2] = add[i22 - 2] = c[1]
            # the step's own output (a fade is applied to it too), as new arrays
            out = tr.out
            return out.x.copy(), out.P + self._pub_add
        if st == TrackState.LOST and self._lock is not None:
            return self._lock[0].copy(), self._lock[1].copy()
        n = self.n_state
        return np.full(n, _NAN), np.full((n, n), _NAN)

    def published_diag(self) -> tuple[float, ...]:
        """:meth:`published`'s state and the diagonal of its covariance as ten Python floats
        (``x``, then ``diag(P)``): the same numbers, bit for bit, without building the arrays
        (an offline row needs no more)."""
        st = self.state
        if st is _TRACKING or st is _ACQUIRING:
            tr = self._best
            assert tr is not None
            xt = tr.ekf.x_tuple
            c = tr.model_c if self.t - tr.model_at < 0.05 else self._model_cov(tr, xt)
            lag, floor2, _ = self._pub_k
            out = tr.out
            p = out.P.diagonal().tolist()
            # published()'s P + add, entry by entry (add is +0.0 off (0,0) and (2,2))
            return (*out.x.tolist(), p[0] + (floor2 + (lag * xt[1]) ** 2 + c[0]), p[1] + 0.0,
                    p[2] + (floor2 + (lag * xt[3]) ** 2 + c[2]), *map(_PLUS_ZERO, p[3:]))
        if st == TrackState.LOST and self._lock is not None:
            x, P = self._lock
            return (*x.tolist(), *P.diagonal().tolist())
        return (_NAN,) * (2 * self.n_state)

    def _model_cov(self, tr: _Track, x: tuple[float, ...]) -> tuple[float, float, float]:
        """``(C_q1q1, C_q1q2, C_q2q2)``, mm², that a relative error ``model_error_rel`` of each
        sensor's eq. (1) makes in the position at the track's state: the Cramér-Rao bound of
        one frame with ``R = diag((eps h_i)^2)`` over (q1, q2, lambda). The error is systematic
        (the fit of Sec. 2.2 against the real response), so averaging frames does not lower it,
        and it grows with range as the sensors' geometry loses leverage. Recomputed every
        50 ms of board time (it follows the state slowly)."""
        eps = self.scfg.model_error_rel
        if eps <= 0.0:
            return (0.0, 0.0, 0.0)
        if self.t - tr.model_at < 0.05:
            return tr.model_c
        tr.model_at = self.t
        meas = self._model_measure(np.array(x), self._arr)
        ok = meas.valid & (meas.h > 0.0)
        c = (self._lost_sig2, 0.0, self._lost_sig2)
        if int(ok.sum()) >= 3:
            H = meas.H[ok][:, (0, 2, 4)]
            w = 1.0 / (eps * meas.h[ok]) ** 2
            try:
                C = np.linalg.inv(H.T @ (H * w[:, None]))
            except np.linalg.LinAlgError:
                C = None
            if C is not None and np.isfinite(C).all() and C[0, 0] > 0.0 and C[1, 1] > 0.0:
                c = (float(C[0, 0]), float(C[0, 1]), float(C[1, 1]))
        tr.model_c = c
        return c

    def time_in_state(self) -> float:
        """Seconds since the last transition (board time; NaN before the first sample)."""
        return self.t - self.t_state if self.t_state == self.t_state else _NAN

    def step(self, t: float, y: FloatArray | list[float]) -> TrackState:
        """Take one frame: board time ``t`` (s) and calibrated signals ``y`` (m,), mV (NaN:
        missing). Returns the state after it; :attr:`track` holds the published estimate."""
        self.t = t
        if self.t_state != self.t_state:
            self.t_state = t
        yl = y.tolist() if isinstance(y, np.ndarray) else list(y)
        st = self.state
        if st is _TRACKING:
            # the steady state, with nothing else to decide: presence, then the track's step
            n = self._presence_only(yl)
            if True in self.stuck:
                yl = [_NAN if s else v for v, s in zip(yl, self.stuck, strict=True)]
            self._tracking(t, yl, n)
            return self.state
        n = self._presence(yl)
        if True in self.stuck:
            yl = [_NAN if s else v for v, s in zip(yl, self.stuck, strict=True)]
        if st == TrackState.TRACKING:
            self._tracking(t, yl, n)
        elif st == TrackState.ACQUIRING:
            self._acquiring(t, yl, n)
        else:
            self._waiting(t, yl, n)
        return self.state

    # -- presence -------------------------------------------------------------------------------

    def _presence(self, y: list[float]) -> int:
        """Update the averaged signals, stuck flags and (in NO_OBJECT) baselines; count the
        sensors that see something."""
        st = self.state
        if st is _TRACKING or st is _LOST or (st is _ACQUIRING and self._abandons < 2):
            return self._presence_only(y)
        a, after, quiet = self._alpha, self._stuck_after, self._quiet
        avg, base, thr = self._avg, self.baseline, self._thr
        last, same, stuck = self._last, self._same, self.stuck
        # Baselines are learned with no object, and also while searching once two searches in
        # a row found nothing in these signals: an offset that does not fit any object
        # (ambient light) must not keep the searches going forever.
        n = 0
        jumped = 0
        changed = False
        onset, k, window = self._onset, self._samples, self._onset_window
        i = -1
        for v in y:
            i += 1
            if v != v:  # missing
                # an average from before an outage (an overloaded front end) is stale: the
                # channel starts again from its baseline, so its return is a fresh onset
                avg[i] = base[i]
                continue
            if v == last[i]:
                same[i] = c = same[i] + 1
                # stuck: frozen while another sensor still changes (all frozen together is a
                # noise-free source or a frozen board, which the link's checks handle)
                if c >= after and quiet < c - 1:
                    stuck[i] = True
            else:
                same[i] = 0
                stuck[i] = False
                last[i] = v
                changed = True
            prev = avg[i]
            avg[i] = e = prev + a * (v - prev)
            if stuck[i]:
                continue
            b, h = base[i], thr[i]
            if v - prev > h and v - b < 4.0 * h:
                # a step in one sample, by no more than ambient light's residual can make
                # (beyond that the front end overloads and flags the channel); an object's
                # signal rises over many samples as it enters the line of sight
                onset[i] = k
            if e - b > h:
                n += 1
                # crossed just now, a few samples after such a step (the average lags it)
                jumped += prev - b <= h and k - onset[i] <= window
        if (st is _NO_OBJECT and n and jumped == n >= self.scfg.common_mode
                and self._samples > self.scfg.confirm):
            # Every seeing sensor stepped up in this very sample from below its threshold: a
            # step of ambient light (or a supply), not an object, whose signals rise over many
            # samples as it enters the lines of sight.
            for i in range(self.m):
                if not stuck[i] and y[i] == y[i]:
                    base[i] = avg[i] = y[i]
            self.common_mode_steps += 1
            n = 0
        if n < self.scfg.min_sensors or self._abandons >= 2:
            # Too few sensors for an object (one channel's ambient step, a drift), or searches
            # that found nothing in these signals twice in a row: the baselines follow. Down
            # freely, up by at most BASELINE_RISE_MV_S (until two searches found nothing): an
            # object that approaches slowly rises in one line of sight before the others, and
            # a baseline that followed it would absorb it (ambient steps are taken at once
            # above, drifts are slower)
            beta = self._beta
            cap = self._rise if self._abandons < 2 else math.inf
            n = 0
            for i in range(self.m):
                if not stuck[i]:
                    b = base[i]
                    d = beta * (avg[i] - b)
                    base[i] = b = b + (d if d < cap else cap)
                    if avg[i] - b > thr[i]:
                        n += 1
        self._quiet = 0 if changed else quiet + 1
        self._samples += 1
        self.n_present = n
        return n

    def _presence_only(self, y: list[float]) -> int:
        """:meth:`_presence` where the baselines stay as they are (an object is, or was just,
        tracked): averages, stuck flags and the count only."""
        a, after = self._alpha, self._stuck_after
        avg, base, thr = self._avg, self.baseline, self._thr
        last, same, stuck = self._last, self._same, self.stuck
        quiet = self._quiet
        n = 0
        changed = False
        i = -1
        for v in y:
            i += 1
            if v == last[i]:                  # (never for a missing one: NaN equals nothing)
                same[i] = k = same[i] + 1
                if k >= after and quiet < k - 1:
                    stuck[i] = True
                if stuck[i]:
                    avg[i] += a * (v - avg[i])
                    continue
            elif v == v:
                same[i] = 0
                stuck[i] = False
                last[i] = v
                changed = True
            else:                             # missing
                continue
            e = avg[i]
            avg[i] = e = e + a * (v - e)
            if e - base[i] > thr[i]:
                n += 1
        self._quiet = 0 if changed else quiet + 1
        self._samples += 1
        self.n_present = n
        return n

    # -- states ---------------------------------------------------------------------------------

    def _waiting(self, t: float, y: list[float], n: int) -> None:
        """NO_OBJECT or LOST: wait for enough sensors, then acquire."""
        if n >= self.scfg.min_sensors:
            self._seen += 1
            if self._seen >= self.scfg.confirm:
                self._start_acquisition(t, y)
            return
        self._seen = 0
        if (self.state == TrackState.LOST
                and t - self.t_state >= self.scfg.no_object_after_s):
            self._best = None
            self._lock = None
            self._go(t, TrackState.NO_OBJECT,
                     f"no sensor saw the object for {self.scfg.no_object_after_s:g} s")

    def _start_acquisition(self, t: float, y: list[float]) -> None:
        sc = self.scfg
        hyps = self._grid.search(np.asarray(self._avg_signals(y)), self.r, k=sc.hypotheses)
        starts: list[tuple[FloatArray, FloatArray]] = []
        # A grid minimum lies somewhere along J's valley (q2 against lambda), not within a
        # grid step of the truth: the prior spans the valley and the iterated update walks it.
        s2 = sc.start_sigma_mm * sc.start_sigma_mm
        v2 = sc.speed_sigma * sc.speed_sigma
        for h in hyps:
            starts.append(self._start(h, s2, v2))
        if self.state == TrackState.ACQUIRING and self._best is not None and _finite(self._best.out):
            # searching again: the best hypothesis so far goes on as one of the starts
            starts.append((self._best.out.x.copy(), self._best.out.P.copy()))
        if self._lock is not None:
            x, P = self._lock
            starts.append((x.copy(), P + np.diag([s2, v2, s2, v2, 0.01, 0.0][:len(x)])))
        elif self._use_x0 and self.cfg.filter.x0 is not None:
            f = self.cfg.filter
            starts.append((np.array(f.x0, dtype=float), np.diag(f.p0).astype(float)))
        self._hyps = [_Track(self.cfg, x, P) for x, P in starts]
        self._acq_steps = 0
        self._acq_present = self.n_present
        self._seen = 0
        self._best = self._hyps[0]
        if self.state == TrackState.LOST:
            self.reacquisitions += 1
        self._go(t, TrackState.ACQUIRING,
                 f"{self.n_present} sensors see an object; {len(starts)} starts")
        self._acquiring(t, y, self.n_present)

    def _start(self, h: Hypothesis, s2: float, v2: float) -> tuple[FloatArray, FloatArray]:
        """A filter's start from a grid hypothesis: position variance ``s2`` (mm²), speed
        variance ``v2`` ((mm/s)²); the filter gives a model's further states their prior."""
        return (np.array([h.q1, 0.0, h.q2, 0.0, h.lam]),
                np.diag([s2, v2, s2, v2, (0.5 * h.lam) ** 2 + 1e-4]))

    def _avg_signals(self, y: list[float]) -> list[float]:
        """Averaged signals less the baselines, for the grid (missing stays NaN)."""
        return [v if v != v else a - b for v, a, b in zip(y, self._avg, self.baseline, strict=True)]

    def _acquiring(self, t: float, y: list[float], n: int) -> None:
        sc = self.scfg
        if n >= self._acq_present + 2 and self._acq_steps:
            # Two more sensors see the object than when the search started (an occlusion
            # ended): search again with what they add.
            self._start_acquisition(t, y)
            return
        if n < sc.min_sensors:
            self._gone += 1
            if self._gone >= sc.lost_after:
                self._abandon(t, f"only {n} sensors see the object")
                return
        else:
            self._gone = 0
        y2r = [0.0 if v != v else v * v * w for v, w in zip(y, self._inv_r, strict=True)]
        alive: list[_Track] = []
        for h in self._hyps:
            o = h.step(t, y, y2r)
            if _finite(o):
                alive.append(h)
        if not alive:
            self.diverged += 1
            self._abandon(t, "every hypothesis diverged", "ERROR")
            return
        alive.sort(key=lambda h: h.score)
        # Hypotheses that converged onto a better one are the same basin: keep one.
        kept: list[_Track] = []
        for h in alive:
            if any(_close(h, k) for k in kept):
                continue
            if h.score - alive[0].score > 4.0 * sc.dominance and kept:
                continue
            kept.append(h)
        self._hyps = kept
        best = kept[0]
        self._best = best
        self._acq_steps += 1
        if self._acq_steps < sc.acquire_min:
            return
        lead = kept[1].score - best.score if len(kept) > 1 else math.inf
        if (lead >= sc.dominance and best.position_sigma() <= sc.track_sigma_mm
                and best.out.n_used >= sc.min_used
                and best.nis_dof <= sc.lock_nis_dof and best.out.x[2] <= sc.track_range_mm
                and (abs(best.out.x[3]) * sc.lag_s <= sc.track_sigma_mm or best.settled())):
            self._hyps = [best]
            self._reset_nis()
            self._lock = None
            self._go(t, TrackState.TRACKING,
                     f"locked: position sigma {best.position_sigma():.2f} mm, score lead "
                     f"{lead:.1f}" if lead != math.inf else
                     f"locked: position sigma {best.position_sigma():.2f} mm, one hypothesis")
            return
        if self._acq_steps >= sc.acquire_max:
            self._abandon(t, f"no hypothesis dominated within {sc.acquire_max} samples")

    def _abandon(self, t: float, reason: str, level: str = "INFO") -> None:
        """An acquisition that does not lock: back to waiting (LOST if there was a lock)."""
        self._hyps = []
        self._seen = 0
        self._best = None
        if self._lock is None:
            self._abandons += 1
        self._go(t, TrackState.LOST if self._lock is not None else TrackState.NO_OBJECT, reason,
                 level)

    def _tracking(self, t: float, y: list[float], n: int) -> None:
        min_sensors, min_used, lost, fade_dof, burn_in, out_range, lost_sig2 = self._trk_k
        tr = self._best
        assert tr is not None
        ekf = tr.ekf
        o = ekf.step_into(t, y, tr.out)
        xt, pt = ekf.x_tuple, ekf.p_tuple
        # x and P's diagonal (where the model's state size puts it in the packed P): a NaN or
        # inf anywhere in P reaches the diagonal within a step
        i22 = tr.i22
        if not math.isfinite(sum(xt) + sum(tr.p_diag(pt))):
            self.diverged += 1
            self._lose(t, "filter diverged (non-finite state)", "ERROR")
            return
        if n < min_sensors:
            self._gone += 1
            if self._gone >= lost:
                self._lose(t, f"signals at the noise floor: {n} sensors see the object")
                return
        elif self._gone:
            self._gone = 0
        used = o.n_used
        if used < min_used:
            self._no_update += 1
            if self._no_update >= lost:
                self._lose(t, f"fewer than {min_used} sensors in the update for {lost} samples")
                return
        elif self._no_update:
            self._no_update = 0
        self.tracked = k = self.tracked + 1
        if used:
            nis = o.nis
            e = tr.nis_dof
            r = nis / used
            tr.nis_dof = e = r if e != e else e + 0.2 * (r - e)
            if e > fade_dof:
                self._fade(tr, min(e / fade_dof, 4.0))
            if k > burn_in:
                a = self.nis_avg
                if a != a:
                    self.nis_avg, self.dof_avg = nis, float(used)
                else:
                    self.nis_avg = a + _NIS_ALPHA * (nis - a)
                    self.dof_avg += _NIS_ALPHA * (used - self.dof_avg)
        else:
            nis = 0.0
        # The windowed NIS against its chi-square band (see :meth:`_window`), inline: this
        # runs at every sample of a track.
        ring, dring, i = self._nis_ring, self._dof_ring, self._nis_i
        self._nis_sum = total = self._nis_sum + nis - ring[i]
        self._dof_sum = dof = self._dof_sum + used - dring[i]
        ring[i] = nis
        dring[i] = used
        i += 1
        w = len(ring)
        self._nis_i = i if i < w else 0
        self._nis_n = filled = self._nis_n + 1
        if filled >= w and total > self._nis_bound[dof]:
            if self._window_over(total, dof):
                return
        elif self._nis_over:
            self._nis_over = 0
        if xt[2] > out_range:
            self._lose(t, f"out of range: q2 {xt[2]:.0f} mm beyond "
                          f"{self.scfg.track_range_mm:g} mm")
            return
        sig2 = pt[0] + pt[i22]
        if sig2 > lost_sig2:
            self._lose(t, f"position sigma {math.sqrt(sig2):.1f} mm above "
                          f"{self.scfg.lost_sigma_mm:g} mm")
            return
        if k % lost == 0 and not (self._gone or self._no_update or self._nis_over):
            # the lock to publish if the track is lost: one from before any evidence of the loss
            # (the filter follows vanishing signals for the samples it takes to decide)
            self._snapshot = self.published()

    def _window_over(self, total: float, dof: int) -> bool:
        """The windowed NIS ``total`` (over ``dof`` degrees of freedom) is beyond its
        chi-square band this sample; True when the track was lost.

        A manoeuvre the constant-velocity model of eq. (3) lags for a moment is not a loss; a
        window that stays beyond its band for a whole window's length is."""
        self._nis_over += 1
        w = len(self._nis_ring)
        if self._nis_over >= w:
            self._lose(self.t, f"windowed NIS {total:.0f} beyond its bound "
                               f"{self._nis_bound[dof]:.0f} ({dof} dof) for {w} samples")
            return True
        return False

    def _fade(self, tr: _Track, factor: float) -> None:
        """Scale the track's kinematic covariance by ``factor`` (fading memory): a manoeuvre the
        constant-velocity model of eq. (3) does not follow shows as innovations larger than S
        says; widening P lets the update follow it and keeps P honest meanwhile."""
        f = math.sqrt(factor)
        tr.ekf.scale_covariance((f, f, f, f, 1.0, 1.0)[:tr.ekf.n_state])
        rows, d = tr.p_views
        d[:4] = f
        # P[:4, :] *= f, then P[:, :4] *= f (x * 1.0 is x: the other columns keep their bits)
        np.multiply(rows, np.float64(f), out=rows)  # (a Python float is converted per call)
        np.multiply(tr.out.P, d, out=tr.out.P)
        self.fades += 1

    def _lose(self, t: float, reason: str, level: str = "WARN") -> None:
        """TRACKING to LOST, keeping the last finite lock for publication and re-acquisition."""
        lock = self._snapshot
        if lock is None and self._best is not None:
            lock = self.published()
        if lock is not None and math.isfinite(float(lock[0].sum()) + float(lock[1].sum())):
            self._lock = lock
        self._hyps = []
        self._seen = 0
        self._go(t, TrackState.LOST, reason, level)

    # -- bookkeeping ----------------------------------------------------------------------------

    def _go(self, t: float, new: TrackState, reason: str, level: str = "INFO") -> None:
        if new == TrackState.ACQUIRING:
            self.acquisitions += 1
        elif new == TrackState.TRACKING:
            self.tracked = 0
            self._abandons = 0
            self._snapshot = None
            self.nis_avg = self.dof_avg = _NAN
        self.events.append(Transition(t=t, old=self.state, new=new, reason=reason, level=level))
        if new != self.state:       # a search started again goes on counting its age
            self.t_state = t
        self.state = new

    def _restart_state(self) -> None:
        self._hyps: list[_Track] = []
        self._best: _Track | None = None
        self._lock: tuple[FloatArray, FloatArray] | None = None
        #: the published state at the last clean tracking sample (see :meth:`_tracking`)
        self._snapshot: tuple[FloatArray, FloatArray] | None = None
        self._seen = 0
        self._gone = 0
        self._no_update = 0
        self._acq_steps = 0
        self._acq_present = 0
        self._reset_nis()

    def _reset_nis(self) -> None:
        self._nis_ring = [0.0] * self.scfg.nis_window
        self._dof_ring = [0] * self.scfg.nis_window
        self._nis_sum = 0.0
        self._dof_sum = 0
        self._nis_i = 0
        self._nis_n = 0
        self._nis_over = 0
        self._gone = 0
        self._no_update = 0


def _packed_diag(n_state: int) -> tuple[int, ...]:
    """Where P[k,k] sits in an n-state filter's packed upper triangle (row by row), k < n:
    row k starts after rows 0..k-1, of n, n-1, ... entries."""
    return tuple(k * n_state - k * (k - 1) // 2 for k in range(n_state))


def _finite(o: StepOut) -> bool:
    return math.isfinite(sum(o.x.tolist()) + sum(o.P.ravel().tolist()))


def _close(a: _Track, b: _Track, mm: float = 2.0) -> bool:
    xa, xb = a.out.x, b.out.x
    return (xa[0] - xb[0]) ** 2 + (xa[2] - xb[2]) ** 2 < mm * mm
