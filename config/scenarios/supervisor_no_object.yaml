# No object at all: one minute of sensor noise. The object is parked far beyond every line of
# sight (q2 = 900 mm: the true signal is exactly 0). The supervisor must stay in NO_OBJECT.
spec: psn-scenario/1
name: supervisor_no_object
description: One minute with no object in front of the sensors
config: ../psn4.yaml
duration_s: 60.0
seed: 177
trajectory: {kind: stationary, q1: 0.0, q2: 900.0}
truth: {kind: fig2, noise_rms_mv: 1.0, adc_lsb_mv: 0.25}
