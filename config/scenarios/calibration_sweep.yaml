# Calibration sweep (paper Sec. 2.2): the white 65.5 mm cylinder stepped over a 1 mm grid in front
# of ONE sensor, s2 of config/psn4.yaml, for `psn-daemon calibrate`. Stream it at 1000 Hz and
# take the cylinder's position from SIM_TRUTH (q1, q2 in the gripper frame G; map it to s2's
# frame (u, w) with psn_daemon.sim.sweep.GridSweep.to_sensor_frame or ^Si T_G).
#
# The grid, in s2's frame (w along the line of sight, u lateral):
#   u: -45 .. +45 mm, as the paper. Points with |u| >= r = 32.75 mm miss the cylinder: they read
#      only noise and the ambient residual (~1 mV) and are to be dropped, as the paper did.
#   w: 34 .. 250 mm (the paper: up to 250 mm). At w = 34 mm and u = 0 the cylinder is 1.25 mm
#      from the sensor face (d = w - r cos(theta)), deep in the < 10 mm region where the paper's
#      Fig. 2 shows the model's largest errors; nearer would be contact. The world models the
#      sensor alone, as on the paper's calibration bench: at the nearest rows and large |u| the
#      cylinder would cross psn4's palm plane (y = 0), which the simulation ignores.
# Serpentine raster, w row by row, 20 ms per point (20 sweeps at 1 kHz), jumps between points:
# 91 x 217 = 19747 points, 394.9 s. After each jump, drop the first 3 sweeps: auto-ranging may
# switch gain once (the first sample can carry the SATURATED flag near the face).
# Another sensor: copy this file and change `sweep.sensor` (s1..s4).
spec: psn-scenario/1
name: calibration_sweep
description: 1 mm calibration grid in front of sensor s2 (paper Sec. 2.2)
config: ../psn4.yaml
duration_s: 394.94        # replaced by the sweep's own length (points x (dwell_s + move_s))
seed: 22
trajectory:               # replaced by the sweep below (psn_daemon.sim.sweep.apply_sweep)
  kind: stationary
  q1: 0.0
  q2: 100.0
reflectance:
  kind: constant
  value: 1.0              # white bond paper: lambda = 1 by definition (Sec. 2.2)
sweep:
  sensor: s2
  lateral_mm: [-45.0, 45.0]
  range_mm: [34.0, 250.0]
  step_mm: 1.0
  dwell_s: 0.02
  move_s: 0.0
truth:
  # The simulated heads' own eq. (1) parameters; config/psn4.yaml holds the filter's fit of
  # them (psn-daemon calibrate on config/scenarios/calibration_sweep.yaml, one sweep a sensor).
  betas:
    s1: [452000.0, 2.00, 1.00, 5.0]
    s2: [438000.0, 1.98, 1.02, 4.6]
    s3: [461000.0, 2.01, 0.98, 5.3]
    s4: [445000.0, 1.99, 1.01, 4.9]
