# A coarse calibration sweep (paper Sec. 2.2) for `psn-daemon calibrate --capture --sim`:
# the white cylinder stepped over a 3 mm grid in front of sensor s2, on the simulated board.
# The paper's sweep is 1 mm over -45..45 mm lateral and up to 250 mm range (19 656 points,
# about 6.5 min of board time at 20 ms a point: config/scenarios/calibration_sweep.yaml); this
# one takes 18 s of board time.
spec: psn-scenario/1
name: calibration_sweep_coarse
description: 3 mm calibration grid in front of s2 (white paper, Fig. 2-like truth)
config: ../psn4.yaml
seed: 7
duration_s: 1.0               # replaced by the sweep's own length
trajectory:
  kind: stationary            # replaced by the sweep's raster
  q1: 0.0
  q2: 80.0
reflectance:
  kind: constant
  value: 1.0                  # white bond paper: lambda = 1 by definition
truth:
  kind: fig2
  noise_rms_mv: 1.0
sweep:
  sensor: s2
  lateral_mm: [-45.0, 45.0]   # u, mm
  range_mm: [36.0, 250.0]     # w, mm (the centre; d = w - r cos(theta) >= 3 mm on axis)
  step_mm: 3.0
  dwell_s: 0.008              # 8 samples per point at 1 kHz; the capture keeps the 4th to 7th
