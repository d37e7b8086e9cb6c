"""Sinks: where estimates go (controller stream, rerun, recorder). No maths here."""
