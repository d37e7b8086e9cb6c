# No object at all: one minute of sensor noise. The object is parked far beyond every line of
# sight (q2 = 900 mm: the true signal is exactly 0). The supervisor must stay in NO_OBJECT.
spec: psn-scenario/1
name: supervisor_no_object
description: One minute with no object in front of the sensors
config: ../psn4.yaml
duration_s: 60.0
seed: 177
trajectory: {kind: stationary, q1: 0.0, q2: 900.0}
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
