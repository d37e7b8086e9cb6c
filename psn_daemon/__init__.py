"""psn: host-side driver daemon for an infra-red Proximity Sensor Network.

Units everywhere inside the package: mm, s, rad. Signals are in mV (see docs/filter.md § Signal units).
"""

__version__ = "0.1.0"
