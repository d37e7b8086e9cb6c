"""Inspection helpers for rerun: entity paths and styles, the gripper-view geometry, the default
blueprint, and the writer that turns estimates into rerun columns (used live and offline)."""
