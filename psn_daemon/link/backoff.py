"""Reconnect delays: exponential backoff with jitter, as pymodbus's ``do_reconnect`` doubles
``reconnect_delay`` up to ``reconnect_delay_max``, plus jitter so that several daemons
re-plugged at once do not retry in lock-step. Reset on the first good frame."""

from __future__ import annotations

import random


class Backoff:
    """Delays ``initial_s, 2·initial_s, 4·initial_s, ... <= max_s``, each scaled by a random
    factor in ``[1 - jitter, 1]`` (so the cap is never exceeded).

    :param initial_s: first delay, s (> 0).
    :param max_s: cap, s (>= initial_s).
    :param jitter: fraction 0..1 of each delay that is randomised.
    :param rng: source of randomness (seed it in tests).
    """

    def __init__(self, initial_s: float, max_s: float, jitter: float = 0.25,
                 rng: random.Random | None = None) -> None:
        if not 0 < initial_s <= max_s:
            raise ValueError(f"need 0 < initial_s <= max_s, got {initial_s}, {max_s}")
        if not 0.0 <= jitter <= 1.0:
            raise ValueError(f"jitter must be in [0, 1], got {jitter}")
        self.initial_s = initial_s
        self.max_s = max_s
        self.jitter = jitter
        self._rng = rng or random.Random()
        self._nominal = initial_s
        self.attempts = 0

    def next(self) -> float:
        """The delay before the next attempt, s; doubles the nominal delay for the one after."""
        d = self._nominal * (1.0 - self.jitter * self._rng.random())
        self._nominal = min(self._nominal * 2.0, self.max_s)
        self.attempts += 1
        return d

    def reset(self) -> None:
        """Back to ``initial_s`` (call on the first good frame after a reconnect)."""
        self._nominal = self.initial_s
        self.attempts = 0
