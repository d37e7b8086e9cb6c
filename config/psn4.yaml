# psn4: the paper's four-sensor Proximity Sensor Network and its cylinder (Petryk & Buehler).
spec: psn-config/1

# Frames and units (see README, "Frames and conventions"):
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
# pair 5 deg. Why:
#  - Lateral position: the left and right pairs see the cylinder at opposite angles theta, so a
#    sideways move raises one side's signal and lowers the other's.
#  - Range against reflectance: lambda scales every signal alike, range does not. With the lines
#    of sight converging, the ratio of outer to inner signals changes with range (theta and d
#    change differently per sensor), which separates q2 from lambda. Parallel sensors would
#    leave q2 and lambda nearly collinear.
#  - Coverage: the tilts are small enough that all four lines of sight pass within r = 32.75 mm
#    of the centre over the working range (|q1| <= 12 mm at q2 = 40 mm up to q2 = 150 mm), so
#    no sensor leaves the model's domain (|u| < r) there. Measured: tools/observability.py.
#  - Calibration: beta1..beta4 below are those of our four hand-made heads (slightly different,
#    as the paper's were); re-fit them with `psn-daemon calibrate`.
sensors:
  - name: s1
    x: -30.0
    y: 0.0
    alpha_deg: 75.0
    beta1: 452000.0        # mV * mm^beta2
    beta2: 2.00
    beta3: 1.00
    beta4: 5.0             # mm
    noise_var: 1.0         # mV^2
  - name: s2
    x: -10.0
    y: 0.0
    alpha_deg: 85.0
    beta1: 438000.0
    beta2: 1.98
    beta3: 1.02
    beta4: 4.6
    noise_var: 1.0
  - name: s3
    x: 10.0
    y: 0.0
    alpha_deg: 95.0
    beta1: 461000.0
    beta2: 2.01
    beta3: 0.98
    beta4: 5.3
    noise_var: 1.0
  - name: s4
    x: 30.0
    y: 0.0
    alpha_deg: 105.0
    beta1: 445000.0
    beta2: 1.99
    beta3: 1.01
    beta4: 4.9
    noise_var: 1.0

filter:
  preset: default          # or: paper (Q = diag(1, 2, 0.1, 0.5, 0.001) per step at 1 kHz, R = I)
  rate_hz: 1000.0
  Q:
    model: cwna            # continuous white-noise acceleration, scaled by each step's tau
    accel_psd: [2000.0, 2000.0]   # mm^2/s^3 for q1 and q2
    lambda_psd: 0.01              # 1/s, random walk of the reflectance gain
  x0: [0.0, 0.0, 80.0, 0.0, 1.0]  # q1 mm, q1_dot mm/s, q2 mm, q2_dot mm/s, lambda
  P0: [400.0, 100.0, 400.0, 100.0, 0.25]
  max_gap_s: 0.5
