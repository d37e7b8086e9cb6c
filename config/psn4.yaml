# psn4: the paper's four-sensor Proximity Sensor Network and its cylinder (Petryk & Buehler).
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

# Layout. The paper does not give one, so this is ours. Four sensors on the palm, in a row
# 60 mm wide, their lines of sight converging: the outer pair tilted 15 deg inwards, the inner
# pair 10 deg. Why:
#  - Lateral position: the left and right pairs see the cylinder at opposite angles theta, so a
#    sideways move raises one side's signal and lowers the other's.
#  - Range against reflectance: lambda scales every signal alike, range does not. With the lines
#    of sight converging, the ratio of outer to inner signals changes with range (theta and d
#    change differently per sensor), which separates q2 from lambda. Parallel sensors would
#    leave q2 and lambda nearly collinear.
#  - The two pairs must not "agree" anywhere in range: where dh/dq2 becomes parallel to
#    dh/dlambda, range is unobservable. With the inner pair at 10 deg that never happens in the
#    working range; q2 and lambda stay strongly correlated there all the same (the weak
#    direction of any intensity PSN), so at long range the filter leans on averaging over many
#    frames. The map of how well this layout determines the state at each range:
#    tools/observability.py.
#  - Coverage: the tilts are small enough that all four lines of sight pass within r = 32.75 mm
#    of the centre over the working range (|q1| <= 12 mm, q2 = 40 mm up to q2 = 150 mm), so
#    no sensor leaves the model's domain (|u| < r) there. Measured: tools/observability.py.
#  - Calibration: beta1..beta4 below are eq. (1) fitted by `psn-daemon calibrate` (default
#    options: soft_l1, |theta| <= 65 deg, d >= 10 mm) to the sweep of
#    config/scenarios/calibration_sweep.yaml (1 mm grid, u -45..45 mm, w 34..250 mm, 17
#    samples a point) of every simulated head, on the offline path. The heads themselves are
#    slightly different from each other, as the paper's were, and their true response departs
#    from eq. (1) as the paper's Fig. 2 shows; the scenarios give their own parameters
#    (truth.betas). A fit, not the heads' parameters, is what the filter needs: at the field's
#    edge (q2 = 120 mm) the heads' own betas bias the estimate by about 2 mm, the fit by at
#    most 0.9 mm. tests/test_psn4_calibration.py refits a coarser sweep and compares.
#    noise_var stays the front end's noise (1 mV rms at the gains far signals use), not the
#    fit's residual (~10 mV^2, systematic model error, which the supervisor's
#    model_error_rel accounts for in the published covariance).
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

