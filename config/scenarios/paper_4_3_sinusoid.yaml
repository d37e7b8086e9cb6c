# Paper Sec. 4.3, "Full State Estimation": the object approaches the PSN along a sinusoid of
# amplitude 8 mm at 0.5 Hz, violating the filter's constant-velocity model (eq. (3)), while its
# reflectance changes continuously. Our reading of the paper: the centre of the oscillation
# moves straight towards the palm (q2 from 140 to 50 mm in 20 s, 4.5 mm/s) and the object swings
# laterally (q1 = 8 sin(2 pi 0.5 t) mm, up to 25 mm/s and 79 mm/s^2); lambda drifts smoothly
# between 1.0 and 0.6 (a non-uniform surface turning in front of the sensors).
spec: psn-scenario/1
name: paper_4_3_sinusoid
description: Sinusoidal approach, 8 mm at 0.5 Hz, varying reflectance (paper Sec. 4.3, Fig. 6)
config: ../psn4.yaml
duration_s: 20.0
seed: 43
trajectory:
  kind: sinusoid
  start: [0.0, 140.0]         # mm, oscillation centre at t = 0
  end: [0.0, 50.0]            # mm, at t = approach_s (default: duration_s)
  axis: q1                    # the swing is lateral
  amplitude: 8.0              # mm
  frequency_hz: 0.5
  phase_deg: 0.0
reflectance:
  kind: keyframes
  interpolation: smooth       # PCHIP: C1, no overshoot
  keyframes:
    - {t: 0.0, lambda: 1.0}
    - {t: 6.0, lambda: 0.8}
    - {t: 11.0, lambda: 0.6}
    - {t: 16.0, lambda: 0.85}
    - {t: 20.0, lambda: 0.75}
truth:
  kind: fig2
  noise_rms_mv: 1.0
  adc_lsb_mv: 0.25
  # The simulated heads' own eq. (1) parameters; config/psn4.yaml holds the filter's fit of
  # them (psn-daemon calibrate on config/scenarios/calibration_sweep.yaml, one sweep a sensor).
  betas:
    s1: [452000.0, 2.00, 1.00, 5.0]
    s2: [438000.0, 1.98, 1.02, 4.6]
    s3: [461000.0, 2.01, 0.98, 5.3]
    s4: [445000.0, 1.99, 1.01, 4.9]
