# psn8: psn4's palm row and its calibration, plus two sensors on each of the gripper's fingers.
# It is the layout tools/observability.py found to tell a cylinder from a flat surface, and both
# from objects outside every model (a box's edge, a glossy ball, two cylinders side by side),
# over the working range; four sensors cannot (docs/observability.md). Everything but the
# sensors is psn4's.
spec: psn-config/1

# Frames and units (see docs/filter.md, "Frames, state and units"):
#   Gripper frame G: x across the palm, y out of the palm towards the object. mm, s, rad inside.
#   Each sensor: x, y = centre of its face in G (mm); alpha_deg = direction of its line of sight,
#   counter-clockwise from G's x-axis (degrees). From these psn builds the paper's ^Si T_G, which
#   maps G into sensor i's frame: w along the line of sight, u 90 deg counter-clockwise of it.
#   Signals (the h of eq. (1)) are in mV; the noise of a sensor is about 1 mV rms, so R = I (mV^2)
#   as in the paper.
object:
  shape: cylinder
  radius: 32.75            # mm: the paper's 65.5 mm-diameter cylinder
  surface: white bond paper

# Layout. The palm row is psn4's (s1..s4, same poses and calibration; psn4.yaml says why). Four
# readings are as many as the cylinder model's static states (q1, q2, lambda and its radius), so
# psn4 fits a cylinder to whatever it sees and cannot say that no model fits; nor can it tell a
# flat plate facing the palm from a large cylinder, as its lines of sight meet both at nearly
# the same angles. The fingers add views from the side:
#  - The gripper's fingers stand at x = -80 and +80 mm (a 160 mm opening: the largest cylinder
#    of the radius model, 70 mm, fits between them with room to spare). Each carries two
#    sensors on its inner face, so the layout stays mirror-symmetric about G's y-axis.
#  - s5, s6 at y = 50 mm, looking 40 deg forward of straight across (alpha 40 and 140 deg):
#    they meet an object's flank, where its width (its radius) shows, and a plate facing the
#    palm at a moderate angle.
#  - s7, s8 at the fingertips, y = 100 mm, looking straight across (alpha 0 and 180 deg): a
#    cylinder between the fingers crosses their lines, a plate facing the palm does not, which
#    is what tells them apart at range. They face each other; the board drives one emitter at a time
#    (multiplexed), so one does not blind the other.
#  - Two finger sensors (one per finger) were not enough in the same analysis: some objects at
#    some ranges stayed within reach of a model; the second pair closes most of those gaps.
#  - Calibration: s5..s8 carry s1..s4's fitted betas (same head design) until they are
#    calibrated themselves (`psn-daemon calibrate`).
sensors:
  - name: s1
    x: -30.0
    y: 0.0
    alpha_deg: 75.0
    beta1: 521574.0        # mV * mm^beta2
    beta2: 2.028599
    beta3: 1.042978
    beta4: 5.7986          # mm
    noise_var: 1.0         # mV^2
  - name: s2
    x: -10.0
    y: 0.0
    alpha_deg: 80.0
    beta1: 501192.0
    beta2: 2.006935
    beta3: 1.063169
    beta4: 5.3629
    noise_var: 1.0
  - name: s3
    x: 10.0
    y: 0.0
    alpha_deg: 100.0
    beta1: 532521.0
    beta2: 2.038705
    beta3: 1.022797
    beta4: 6.1082
    noise_var: 1.0
  - name: s4
    x: 30.0
    y: 0.0
    alpha_deg: 105.0
    beta1: 511442.0
    beta2: 2.017788
    beta3: 1.053107
    beta4: 5.6842
    noise_var: 1.0
  - name: s5
    x: -80.0
    y: 50.0
    alpha_deg: 40.0
    beta1: 521574.0        # as s1
    beta2: 2.028599
    beta3: 1.042978
    beta4: 5.7986
    noise_var: 1.0
  - name: s6
    x: 80.0
    y: 50.0
    alpha_deg: 140.0
    beta1: 511442.0        # as s4
    beta2: 2.017788
    beta3: 1.053107
    beta4: 5.6842
    noise_var: 1.0
  - name: s7
    x: -80.0
    y: 100.0
    alpha_deg: 0.0
    beta1: 501192.0        # as s2
    beta2: 2.006935
    beta3: 1.063169
    beta4: 5.3629
    noise_var: 1.0
  - name: s8
    x: 80.0
    y: 100.0
    alpha_deg: 180.0
    beta1: 532521.0        # as s3
    beta2: 2.038705
    beta3: 1.022797
    beta4: 6.1082
    noise_var: 1.0

# The supervisor over the filter: whether an object is there, acquisition from nothing (a grid
# over the field of view; filter.x0 below is one more start), loss and re-acquisition
# (docs/filter.md). Every key is optional; these are the defaults that matter most.
supervisor:
  presence_sigma: 6.0      # a sensor sees the object this many noise sigmas above its baseline
  min_sensors: 2           # sensors that must see it to acquire or keep a track
  track_range_mm: 130.0    # farthest q2 at which a track is taken or kept
  lost_after: 10           # samples of too few sensors (or too few in the model) that lose a track
  no_object_after_s: 0.3   # silence after which a lost track becomes "no object"
  model_error_mm: 0.5      # sigma added to the published position (a floor), mm
  model_error_rel: 0.01    # relative error of eq. (1) per sensor; its position error grows with range

filter:
  preset: default          # or: paper (Q = diag(1, 2, 0.1, 0.5, 0.001) per step at 1 kHz, R = I)
  rate_hz: 1000.0
  # Tuned on the paper's experiments in simulation against a truth that is not eq. (1)
  # (`psn-daemon experiments`; docs/filter.md, results in docs/experiments.md).
  Q:
    model: cwna            # continuous white-noise acceleration, scaled by each step's tau
    accel_psd: [500.0, 500.0]     # mm^2/s^3 for q1 and q2: follows Sec. 4.3's 8 mm, 0.5 Hz
                                  # swing (79 mm/s^2); larger values are noisier at rest
    lambda_psd: 0.001             # 1/s, random walk of the reflectance gain; the 0.2 -> 1 step
                                  # of Sec. 4.2 still reconverges in ~0.04 s
  x0: [0.0, 0.0, 80.0, 0.0, 1.0]  # q1 mm, q1_dot mm/s, q2 mm, q2_dot mm/s, lambda
  # P0 is honest: x0 is a guess, 20 mm (1 sigma) from the truth in each axis, the object may
  # already move at ~20 mm/s, and its reflectance is unknown to ~50 % (sigma 0.5; 0.2 is black
  # card, 1 white paper). With such a P0, H P H^T >> R, and the paper's single update, eq. (5),
  # takes nearly the full linearised Gauss-Newton step; with h ~ 1/d^2 that step from 20 mm
  # off overshoots out of the model's domain (|u| >= r for every sensor), where the plain EKF
  # stays lost. The iterated update below relinearises h at each iterate and halves steps that
  # raise the MAP cost or leave the domain (IEKF, Bell & Cathey 1993; docs/filter.md), so the
  # first frame lands close to the truth even from 20 mm off.
  P0: [400.0, 400.0, 400.0, 400.0, 0.25]   # mm^2, (mm/s)^2, mm^2, (mm/s)^2, lambda^2
  # Gauss-Newton iterations of each update (1 = the paper's EKF exactly), stopping once a step
  # moves the position by < tol_mm. Only updates whose plain eq. (5) step moves the position by
  # >= iterate_above_mm are iterated (acquisition, re-acquisition); smaller ones (the steady
  # state's tens of µm) are the plain EKF's, at its cost (docs/filter.md § The iterated update).
  update:
    iterations: 5
    tol_mm: 1.0e-3
    iterate_above_mm: 0.5
  # No Mahalanobis gate: the legitimate large innovations (initial error, a reflectance step
  # of 0.2 -> 1, ~190 mV against S of ~2 mV^2) would be gated out and the filter locked out.
  gate_mahalanobis2: null
  max_gap_s: 0.5

