"""The ISA troposphere: pressure of an altitude and the inverse, for the simulator's barometer and the
barometer the autopilot synthesises when a simulator sends none (estimation/synthetic.py)."""

from __future__ import annotations

SEA_LEVEL_HPA = 1013.25


def pressure_hpa(alt_amsl_m: float) -> float:
    """ISA troposphere: the barometer's pressure at an altitude above mean sea level."""
    return SEA_LEVEL_HPA * (1.0 - 2.25577e-5 * alt_amsl_m) ** 5.25588


def pressure_altitude_m(p_hpa: float) -> float:
    """ISA altitude of a pressure (the inverse of pressure_hpa)."""
    return (1.0 - (p_hpa / SEA_LEVEL_HPA) ** (1.0 / 5.25588)) / 2.25577e-5
