"""Entity paths, colours and timeline of psn's rerun recordings (docs/live-view.md).

Every path psn logs to is built here, so the writer, the blueprint, the tests and the docs agree.
Colours are RGB(A) 0-255. The estimate's colour is deliberately a saturated orange that nothing
else in the viewer uses, so a screenshot test can find it in the gripper view.
"""

from __future__ import annotations

import logging

log = logging.getLogger(__name__)

#: The timeline every temporal row is on: the board's clock, as a duration since its epoch.
TIMELINE = "board_time"
APPLICATION_ID = "psn"

def device_prefix(device: str) -> str:
    """The entity subtree of one device's data, ``/<device>``: every path below is under it,
    so several devices share one recording (device names are Zenoh key chunks, also valid
    entity path parts: letters, digits, ``-``, ``_``)."""
    return "/" + device if device else ""


# -- entity paths ---------------------------------------------------------------------------------
GRIPPER = "/gripper"                      #: origin of the 2-D view
FRAME_G = "/gripper/G"                    #: the gripper frame G (a y-flip so that +y points up)
PALM = f"{FRAME_G}/palm"
SENSORS = f"{FRAME_G}/sensors"            #: sensor face centres (points, labelled)
SENSOR_FACES = f"{FRAME_G}/sensors/faces"
SENSOR_LOS = f"{FRAME_G}/sensors/los"     #: lines of sight
SENSOR_HITS = f"{FRAME_G}/sensors/hits"   #: where each line of sight meets the estimated cylinder
# The estimate and the truth are placed by a Transform3D (translation to (q1, q2)) on their
# entity; their outline and centre are static children, so a redraw costs one small row.
EST = f"{FRAME_G}/estimate"               #: Transform3D: translation (q1, q2)
EST_OUTLINE = f"{EST}/outline"            #: estimated cylinder outline (static, radius r)
EST_CENTRE = f"{EST}/centre"
EST_COV = f"{EST}/cov_2sigma"             #: 2σ ellipse: unit circle under mat3x3 L, L Lᵀ = 4 P₂
EST_COV_MAG = f"{EST}/cov_2sigma_magnified"  #: the same × k (label "2σ ×k") while it is tiny
EST_TRAIL = f"{FRAME_G}/trail"            #: past estimated centres, fading
EST_SHAPE = f"{FRAME_G}/recognised"       #: the recognised object's outline in G (circle, line)
TRUTH = f"{FRAME_G}/truth"                #: true cylinder (simulated board only): Transform3D
TRUTH_OUTLINE = f"{TRUTH}/outline"
TRUTH_CENTRE = f"{TRUTH}/centre"

STATE = "/state"                          #: /state/<name>: [value, +2σ, −2σ]


def state_path(name: str) -> str:
    return f"{STATE}/{name}"


def truth_path(name: str) -> str:
    """The true value of a state, a child of its state entity so both share one plot."""
    return f"{STATE}/{name}/truth"


SENSOR_SERIES = "/sensors"                #: /sensors/<name>: [signal y, h(x̂)] in mV


def sensor_path(name: str) -> str:
    return f"{SENSOR_SERIES}/{name}"


COUNTS = "/raw/counts"                    #: raw ADC counts, one series per sensor
GAIN = "/raw/gain"                        #: gain index, one series per sensor
INNOVATION = "/filter/innovation"         #: y − h(x̂⁻), mV, one series per sensor
NIS = "/filter/nis"                       #: [NIS, χ²₀.₉₅(n_used)]
TRACE_P = "/filter/trace_P"               #: trace of P (the paper's proposed health monitor)
N_USED = "/filter/n_used"
LOOP_US = "/health/loop_us"               #: the daemon's time per frame, max since the previous point, µs
HEALTH = "/health/status"                 #: 0 OK, 1 WARN, 2 ERROR, 3 STALE
TRACK = "/filter/track"                   #: the supervisor's state: 0 NO_OBJECT .. 3 LOST
EVENTS = "/events"                        #: TextLog

# -- colours --------------------------------------------------------------------------------------
EST_RGB = (255, 120, 0)                   # saturated orange: the estimate, everywhere
EST_BAND_RGB = (255, 190, 120)
COV_RGB = (255, 220, 0)                   # yellow: the 2σ ellipse
TRUTH_RGB = (40, 200, 90)                 # green: simulator truth
SENSOR_RGB = (90, 160, 255)
LOS_RGBA = (90, 160, 255, 110)
PALM_RGB = (150, 150, 150)
H_PRED_RGB = (200, 200, 200)
CHI2_RGB = (220, 60, 60)
TRACK_RGB = (255, 255, 255)               # the track state's step series

#: One colour per sensor for multi-series plots (counts, gain, innovation); up to 8, then reused.
SENSOR_PALETTE = (
    (90, 160, 255), (230, 80, 200), (0, 200, 200), (170, 120, 255),
    (120, 200, 60), (255, 90, 90), (200, 170, 90), (160, 160, 160),
)


def sensor_colour(i: int) -> tuple[int, int, int]:
    return SENSOR_PALETTE[i % len(SENSOR_PALETTE)]
