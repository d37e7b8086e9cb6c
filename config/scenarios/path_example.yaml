# A piecewise path read from waypoints: the object enters from the right, pauses, sweeps left
# and closes in, with reflectance keyframes. Every truth parameter is shown with its default.
spec: psn-scenario/1
name: path_example
description: Piecewise path through waypoints with reflectance keyframes
config: ../psn4.yaml
duration_s: 12.0
seed: 7
trajectory:
  kind: piecewise
  interpolation: smooth       # linear | smooth (PCHIP: C1, never overshoots a waypoint)
  waypoints:                  # t in s; q1, q2 in mm in the gripper frame G
    - {t: 0.0, q1: 10.0, q2: 120.0}
    - {t: 3.0, q1: 10.0, q2: 90.0}
    - {t: 5.0, q1: 10.0, q2: 90.0}
    - {t: 9.0, q1: -8.0, q2: 70.0}
    - {t: 12.0, q1: 0.0, q2: 55.0}
reflectance:
  kind: keyframes
  interpolation: linear       # linear | smooth
  keyframes:
    - {t: 0.0, lambda: 1.0}
    - {t: 6.0, lambda: 1.0}
    - {t: 8.0, lambda: 0.5}
truth:
  kind: fig2                  # fig2 | eq1
  noise_rms_mv: 1.0           # white noise, mV rms
  adc_lsb_mv: 0.25            # offline quantisation step, mV (0: none)
  adc_full_scale_mv: 5000.0   # offline clip level, mV
  angle_exponent: 1.1         # non-Lambertian cos^p
  angle_knee_deg: 72.0        # the response collapses beyond this angle ...
  angle_knee_width_deg: 3.0   # ... over about this width
  near_field_mm: 6.0          # near-field roll-off scale
  distance_bias: 0.02         # smooth relative bias amplitude
  distance_bias_ref_mm: 60.0
  distance_bias_scale_mm: 60.0
  # betas:                    # optional: a sensor whose truth differs from its config betas
  #   s2: [440000.0, 1.98, 1.02, 4.6]
