"""Messages the daemon's real-time loop hands to its sinks. Frozen; arrays are owned copies.

Times: ``t_board_us`` is the board's clock (unwrapped to 64 bits, µs) and is the only time the
filter sees; ``t_host_ns`` is the host's receive time (``time.monotonic_ns()``), kept for
latency measurements and the raw log, never used by the filter.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray


class Health(enum.IntEnum):
    """Overall daemon health, as robot_localization's diagnostics report it."""

    OK = 0
    WARN = 1
    ERROR = 2
    STALE = 3


class TrackState(enum.IntEnum):
    """What the supervisor knows of the object (:mod:`psn_daemon.estimation.supervisor`).

    NO_OBJECT: too few sensors see anything; the state is NaN. ACQUIRING: something is seen
    and hypotheses are being tested; the state is the best one's, not yet to be trusted.
    TRACKING: a lock; the state and its covariance are the filter's. LOST: the lock was lost;
    the state is the last lock, frozen (``track_age_s`` says for how long).
    """

    NO_OBJECT = 0
    ACQUIRING = 1
    TRACKING = 2
    LOST = 3


class ObjectClass(enum.IntEnum):
    """What the object in front of the sensors was recognised as
    (:mod:`psn_daemon.estimation.bank`).

    UNKNOWN: no candidate model fits the signals, or none is yet recognised (the track state is
    then never TRACKING). CYLINDER: a cylinder (the estimate's size is its radius, mm). PLANE: a
    flat surface (the size is its orientation, rad). CORNER: two faces meeting, as on a box.
    """

    UNKNOWN = 0
    CYLINDER = 1
    PLANE = 2
    CORNER = 3


class EstimateFlag(enum.IntFlag):
    """Per-estimate flags carried to the controller."""

    NONE = 0
    REINIT = 1          # the filter was (re-)initialised at this sample
    SEQ_GAP = 2         # frames were lost before this one (multi-step prediction)
    OUT_OF_MODEL = 4    # at least one sensor was out of the model's domain
    GATED = 8           # at least one measurement was gated out
    SATURATED = 16      # at least one channel reported ADC saturation
    NO_UPDATE = 32      # no sensor was used: prediction only


@dataclass(frozen=True, eq=False)
class Estimate:
    """One EKF estimate, published for every SAMPLES frame the daemon processes.

    :param seq: the frame's board sequence number.
    :param t_board_us: board timestamp of the frame, µs, unwrapped (monotonic across u32 wraps).
    :param t_host_ns: host receive time of the frame, ns (``time.monotonic_ns``).
    :param x: state ``[q1 mm, q1_dot mm/s, q2 mm, q2_dot mm/s, lambda]`` in the gripper frame.
    :param P: full 5×5 covariance in the squares of those units.
    :param nis: normalised innovation squared over the used sensors (NaN when none was used).
    :param n_used: how many sensors entered the update.
    :param health: overall daemon health at this estimate.
    :param flags: :class:`EstimateFlag` bits.
    :param track: the supervisor's :class:`TrackState` at this estimate.
    :param track_age_s: board time spent in that state, s.
    :param object_class: what the object was recognised as (:class:`ObjectClass`; UNKNOWN
        unless ``track`` is TRACKING).
    :param object_p: the posterior probability of the most probable object model, 0..1 (NaN
        with no object; 1 for a pinned model while tracking).
    :param size: the recognised object's size: a cylinder's radius (mm) or a flat surface's
        orientation (rad, the bearing of its nearest point from the palm's normal towards +q1);
        NaN when UNKNOWN.
    :param size_sigma: its sigma, same unit (0 for a radius the config fixes).
    :param index: the estimate's number in the daemon's output (0, 1, 2, ...; consecutive across
        reconnects and re-initialisations), the counter by which a controller sees a lost
        datagram (``seq`` counts every frame type of the board).
    """

    seq: int
    t_board_us: int
    t_host_ns: int
    x: NDArray[np.float64]
    P: NDArray[np.float64]
    nis: float
    n_used: int
    health: Health
    flags: EstimateFlag
    index: int = field(default=0, kw_only=True)
    track: TrackState = field(default=TrackState.TRACKING, kw_only=True)
    track_age_s: float = field(default=0.0, kw_only=True)
    object_class: ObjectClass = field(default=ObjectClass.UNKNOWN, kw_only=True)
    object_p: float = field(default=math.nan, kw_only=True)
    size: float = field(default=math.nan, kw_only=True)
    size_sigma: float = field(default=math.nan, kw_only=True)

    @property
    def t_board_s(self) -> float:
        return self.t_board_us * 1e-6
