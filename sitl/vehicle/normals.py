"""Standard normal draws from a numpy Generator, handed out as floats from blocks drawn ahead.

A Generator's standard_normal(n) gives the same numbers, in the same order, as n draws of one at a
time (the ziggurat takes each number's bits from the bit generator in turn and keeps nothing
between calls; tests/test_sensors.py checks it), so drawing ahead changes no value a model reads.
It saves a numpy call and an array for the handful of floats a model needs every physics step.
The Generator must then be drawn from only through this object.
"""

from __future__ import annotations

import numpy as np


class Normals:
    BLOCK = 1024

    def __init__(self, rng: np.random.Generator, block: int = BLOCK):
        self.rng = rng
        self.block = block
        self._buffer: list[float] = []
        self._at = 0

    def take(self, n: int) -> list[float]:
        """The next n standard normal draws."""
        at = self._at
        end = at + n
        if end > len(self._buffer):
            self._buffer = self._buffer[at:] + self.rng.standard_normal(max(self.block, n)).tolist()
            at, end = 0, n
        self._at = end
        return self._buffer[at:end]

    def one(self) -> float:
        """The next draw."""
        at = self._at
        if at >= len(self._buffer):
            self._buffer, at = self.rng.standard_normal(self.block).tolist(), 0
        self._at = at + 1
        return self._buffer[at]
