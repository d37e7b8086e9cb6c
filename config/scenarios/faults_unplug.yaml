# Fault injection: the USB cable is pulled at 1.0 s and plugged back 0.5 s (wall clock) later.
# The pty closes (pyserial raises SerialException, as on a real unplug) and a new one appears;
# run with `--link /tmp/psn-sim` so the daemon finds it at the same path. Like a bus-powered
# board, the re-plugged board boots afresh: seq from 0, idle until START.
spec: psn-scenario/1
name: faults_unplug
description: USB unplug at 1 s, re-plug 0.5 s later
config: ../psn4.yaml
duration_s: 4.0
seed: 53
trajectory:
  kind: sinusoid
  start: [0.0, 90.0]
  amplitude: 8.0
  frequency_hz: 0.5
faults:
  disconnects:
    - {at_s: 1.0, reconnect_after_s: 0.5}
