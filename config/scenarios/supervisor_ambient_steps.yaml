# No object, and the light changes: one minute of sensor noise with steps of the ambient light
# on every channel and on some (a lamp to one side), into the front end's overload and down to
# darkness, and sensors that stick. The supervisor must never report TRACKING. The steps move
# the demodulator's residual by ambient_rejection (0.002) times the change: darkness to a lamp
# (0 to 2800 mV) is +5.6 mV, just under the presence threshold of 6 noise sigmas. Above
# 3000 mV the front end is overloaded: the board flags AMBIENT_OVERLOAD and the daemon drops
# the channel (offline its sample is NaN).
spec: psn-scenario/1
name: supervisor_ambient_steps
description: One minute with no object, ambient-light steps and stuck sensors
config: ../psn4.yaml
duration_s: 60.0
seed: 178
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
faults:
  ambient_steps:
    - {at_s: 4.0, ambient_mv: 2800.0}                   # a lamp switched on: +4.8 mV
    - {at_s: 9.0, ambient_mv: 6000.0}                   # sunlight: overload
    - {at_s: 14.0, ambient_mv: 400.0}                   # back to the room
    - {at_s: 17.0, ambient_mv: 0.0}                     # darkness: -0.8 mV
    - {at_s: 20.0, ambient_mv: 2800.0}                  # a lamp in the dark: +5.6 mV
    - {at_s: 25.0, ambient_mv: 0.0}
    - {at_s: 28.0, ambient_mv: 2800.0, channels: [0, 1]}  # ... to one side: +5.6 mV on two
    - {at_s: 33.0, ambient_mv: 400.0}
    - {at_s: 36.0, ambient_mv: 5000.0, channels: [0, 1]}  # sunlight on one side: overload
    - {at_s: 41.0, ambient_mv: 9000.0, channels: [1, 2, 3]}
    - {at_s: 46.0, ambient_mv: 400.0}
    - {at_s: 49.0, ambient_mv: 7000.0, channels: [3]}
    - {at_s: 53.0, ambient_mv: 400.0}
  stuck:
    - {channel: 2, at_s: 6.0, until_s: 12.0, value_mv: 37.0}
    - {channel: 1, at_s: 21.0, until_s: 27.0}
    - {channel: 3, at_s: 40.0, until_s: 55.0, value_mv: 60.0}
    - {channel: 0, at_s: 45.0, until_s: 52.0, value_mv: 25.0}
