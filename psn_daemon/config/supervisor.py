"""The ``supervisor:`` config section: thresholds of the track supervisor over the EKF.

YAML (every key optional; the defaults below)::

    supervisor:
      presence_sigma: 6.0        # a sensor sees the object this many noise sigmas above its baseline
      min_sensors: 2             # sensors that must see it to acquire or keep a track
      track_range_mm: 130.0      # farthest q2 at which a track is taken or kept, mm
      track_sigma_mm: 2.0        # position sigma below which a hypothesis may lock, mm
      lost_after: 10             # samples of too few sensors (or none in model) that lose a track
      no_object_after_s: 0.3     # silence after which LOST becomes NO_OBJECT, s
      model_error_mm: 0.5        # sigma added to the published position, mm
      field_of_view:             # the region searched when acquiring, mm
        q1_mm: [-60.0, 60.0]
        q2_mm: [15.0, 200.0]
        step_mm: 4.0

What each key does: :class:`SupervisorConfig` and docs/filter.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from psn_daemon.config.validate import Node


@dataclass(frozen=True)
class FieldOfView:
    """The region of G searched for an object, mm, and the grid step.

    :param q1_range: lateral extent (min, max), mm.
    :param q2_range: range extent (min, max), mm (in front of the palm).
    :param step: grid step, mm; the hypotheses' initial sigma follows from it.
    :param lam_range: reflectance gains considered (min, max), dimensionless.
    """

    q1_range: tuple[float, float] = (-60.0, 60.0)
    q2_range: tuple[float, float] = (15.0, 200.0)
    step: float = 4.0
    lam_range: tuple[float, float] = (0.05, 2.0)


@dataclass(frozen=True)
class SupervisorConfig:
    """Thresholds of :class:`~psn_daemon.estimation.supervisor.Supervisor` (YAML
    ``supervisor:``). Counts are samples, times s.

    :param presence_sigma: a sensor sees the object when its averaged signal exceeds its
        baseline by this many noise sigmas (sqrt of its R entry).
    :param presence_window: samples averaged for presence (an EWMA of this span).
    :param min_sensors: sensors that must see the object to acquire or keep a track.
    :param min_used: sensors that must enter the update to take or keep a lock: q1, q2 and
        lambda are three unknowns, which fewer sensors cannot determine.
    :param confirm: consecutive samples with enough sensors before an acquisition starts.
    :param stuck_after: identical readings in a row that mark a sensor as stuck.
    :param common_mode: at least this many sensors stepping across their threshold in one
        sample (and every sensor that sees anything doing so) is a step of ambient light,
        taken into the baselines rather than seen as an object.
    :param hypotheses: grid starts run side by side while acquiring.
    :param dominance: score lead (a chi-square difference) that decides among hypotheses.
    :param speed_sigma: prior sigma of each velocity component of a grid start, mm/s (an
        object may enter at a few hundred mm/s).
    :param start_sigma_mm: prior sigma of each position component of a grid start, mm.
    :param acquire_min: samples every acquisition runs before it may decide.
    :param acquire_max: samples after which an undecided acquisition starts over.
    :param track_sigma_mm: position sigma, sqrt(P_q1 + P_q2), below which a track is a lock.
    :param track_range_mm: the farthest q2 at which a track is taken or kept, mm. Beyond it
        range and reflectance trade off almost exactly (``tools/observability.py``): an object
        far away and a small offset on every sensor (ambient light) look alike, and P cannot
        be trusted there.
    :param lock_nis_dof: a lock also needs the hypothesis's recent NIS per sensor (an EWMA
        over about 10 samples) at or below this: its P is believed only where its
        predictions fit (far away, q2 and lambda trade off and P can be overconfident).
    :param fade_nis_dof: while tracking, a recent NIS per sensor (EWMA over about 10 samples)
        above this widens the kinematic part of P by their ratio (at most 4x per sample).
    :param lost_sigma_mm: position sigma above which a track is lost.
    :param nis_window: samples in the windowed NIS.
    :param nis_burn_in: samples after a lock left out of the running NIS average.
    :param nis_p: upper tail of the windowed NIS's chi-square band (probability).
    :param nis_scale: the band's bound is multiplied by this, for the model's own error
        against a real sensor (eq. (1) is a fit, Fig. 2).
    :param lost_after: consecutive samples with too few sensors (or none in the model) that
        lose a track.
    :param no_object_after_s: silence after which LOST becomes NO_OBJECT.
    :param baseline_tau_s: time constant of the baseline learned in NO_OBJECT.
    :param model_error_mm: sigma added to each published position component, mm: eq. (1) is a
        fit with systematic errors (the paper's Fig. 2) that averaging over frames does not
        remove, so P alone would claim more than the filter knows.
    :param model_error_rel: relative error of each sensor's eq. (1) against its real response
        (dimensionless); the position error it makes, the one-frame Cramér-Rao bound with
        ``R = diag((model_error_rel h_i)^2)``, is added to the published covariance.
    :param lag_s: per axis, the published position sigma also holds the estimated speed times
        this, s: the constant-velocity model of eq. (3) lags an object that brakes or speeds
        up, and along the range the lag hides in the reflectance (q2 against lambda), where
        the innovations do not show it.
    :param field_of_view: the region searched when acquiring.
    """

    presence_sigma: float = 6.0
    presence_window: int = 4
    min_sensors: int = 2
    min_used: int = 3
    confirm: int = 1
    stuck_after: int = 50
    common_mode: int = 1
    hypotheses: int = 3
    dominance: float = 16.0
    speed_sigma: float = 300.0
    start_sigma_mm: float = 15.0
    acquire_min: int = 10
    acquire_max: int = 250
    track_sigma_mm: float = 2.0
    track_range_mm: float = 130.0
    lock_nis_dof: float = 2.0
    fade_nis_dof: float = 1.3
    lost_sigma_mm: float = 10.0
    nis_window: int = 100
    nis_burn_in: int = 100
    nis_p: float = 0.999
    nis_scale: float = 3.0
    lost_after: int = 10
    no_object_after_s: float = 0.3
    baseline_tau_s: float = 1.0
    model_error_mm: float = 0.5
    model_error_rel: float = 0.01
    lag_s: float = 0.015
    field_of_view: FieldOfView = field(default_factory=FieldOfView)


#: YAML key -> (field, kind, lower bound); kinds: "f" float, "i" int. Keys not in mm or s carry
#: their unit in the name where they have one.
_KEYS: dict[str, tuple[str, str, float]] = {
    "presence_sigma": ("presence_sigma", "f", 0.0),
    "presence_window": ("presence_window", "i", 1),
    "min_sensors": ("min_sensors", "i", 1),
    "min_used": ("min_used", "i", 1),
    "confirm": ("confirm", "i", 1),
    "stuck_after": ("stuck_after", "i", 2),
    "common_mode": ("common_mode", "i", 1),
    "hypotheses": ("hypotheses", "i", 1),
    "dominance": ("dominance", "f", 0.0),
    "speed_sigma_mm_s": ("speed_sigma", "f", 0.0),
    "start_sigma_mm": ("start_sigma_mm", "f", 0.0),
    "acquire_min": ("acquire_min", "i", 1),
    "acquire_max": ("acquire_max", "i", 2),
    "track_sigma_mm": ("track_sigma_mm", "f", 0.0),
    "track_range_mm": ("track_range_mm", "f", 0.0),
    "lock_nis_dof": ("lock_nis_dof", "f", 0.0),
    "fade_nis_dof": ("fade_nis_dof", "f", 0.0),
    "lost_sigma_mm": ("lost_sigma_mm", "f", 0.0),
    "nis_window": ("nis_window", "i", 2),
    "nis_burn_in": ("nis_burn_in", "i", 0),
    "nis_p": ("nis_p", "f", 0.5),
    "nis_scale": ("nis_scale", "f", 0.0),
    "lost_after": ("lost_after", "i", 1),
    "no_object_after_s": ("no_object_after_s", "f", 0.0),
    "baseline_tau_s": ("baseline_tau_s", "f", 0.0),
    "model_error_mm": ("model_error_mm", "f", 0.0),
    "model_error_rel": ("model_error_rel", "f", 0.0),
    "lag_s": ("lag_s", "f", 0.0),
}


def _range(node: Node, unit: str) -> tuple[float, float]:
    lo, hi = node.as_floats(2, unit=unit)
    if not lo < hi:
        raise node.error(f"expected [min, max] with min < max, got [{lo}, {hi}]")
    return lo, hi


def parse_supervisor(node: Node) -> SupervisorConfig:
    """Parse the ``supervisor:`` section (absent gives the defaults)."""
    if node.value is None:
        return SupervisorConfig()
    f = node.mapping(optional=(*_KEYS, "field_of_view"))
    kw: dict[str, object] = {}
    for key, (name, kind, lo) in _KEYS.items():
        if key in f:
            n = f.get(key)
            kw[name] = n.as_int(lo=int(lo)) if kind == "i" else n.as_float(lo=lo, lo_open=True)
    if "nis_p" in kw and not float(kw["nis_p"]) < 1.0:  # type: ignore[arg-type]
        raise f.get("nis_p").error(f"expected a probability below 1, got {kw['nis_p']}")
    if (fv := f.opt("field_of_view")) is not None:
        ff = fv.mapping(optional=("q1_mm", "q2_mm", "step_mm", "lambda"))
        d = FieldOfView()
        kw["field_of_view"] = FieldOfView(
            q1_range=_range(ff.get("q1_mm"), "mm") if "q1_mm" in ff else d.q1_range,
            q2_range=_range(ff.get("q2_mm"), "mm") if "q2_mm" in ff else d.q2_range,
            step=ff.get("step_mm").as_float(lo=0.5, hi=50.0, unit="mm") if "step_mm" in ff
            else d.step,
            lam_range=_range(ff.get("lambda"), "") if "lambda" in ff else d.lam_range)
    return SupervisorConfig(**kw)  # type: ignore[arg-type]
