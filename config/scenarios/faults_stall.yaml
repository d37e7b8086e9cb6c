# Fault injection: the firmware hangs. At 1.0 s nothing leaves the board for 300 ms (wall clock,
# also in --fast mode) and the sweeps due meanwhile are missed: SAMPLES timestamps jump by
# ~300 ms, the sequence number does not skip, STATUS.overruns counts the missed sweeps. At 2.0 s
# a USB-side stall of 200 ms: sweeps are taken and arrive in one burst afterwards.
spec: psn-scenario/1
name: faults_stall
description: A 300 ms firmware hang and a 200 ms buffered USB stall
config: ../psn4.yaml
duration_s: 3.0
seed: 52
trajectory: {kind: stationary, q1: 5.0, q2: 70.0}
faults:
  stalls:
    - {at_s: 1.0, duration_ms: 300, buffered: false}
    - {at_s: 2.0, duration_ms: 200, buffered: true}
