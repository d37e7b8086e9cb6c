# A flat plate tilted against the palm: it approaches at 10 deg to 60 mm, then turns to 25 deg
# while it holds that distance, and stays. What it is for: the flat surface model's orientation
# (the bearing of its nearest point, atan2(q1, q2)), moving and still. The trajectory is the
# plate's nearest point to G's origin, in polar waypoints (distance, bearing from the palm's
# normal towards +x).
spec: psn-scenario/1
name: object_plane_tilted
description: A plate approaches at 10 deg to 60 mm, then turns to 25 deg and holds
config: ../psn4.yaml
duration_s: 4.0
seed: 360
object: {kind: plane}
trajectory:
  kind: polar
  interpolation: smooth
  waypoints:
    - {t: 0.0, distance: 100.0, bearing_deg: 10.0}
    - {t: 1.2, distance: 60.0, bearing_deg: 10.0}
    - {t: 2.5, distance: 60.0, bearing_deg: 25.0}
    - {t: 4.0, distance: 60.0, bearing_deg: 25.0}
reflectance: {kind: constant, value: 0.8}
truth: {kind: fig2, noise_rms_mv: 1.0, adc_lsb_mv: 0.25}
