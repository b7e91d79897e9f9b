"""The Earth's magnetic field by position: the World Magnetic Model (WMM2025, through pygeomag).

One model for the simulator (the field its magnetometer reads) and the estimator (the declination
and inclination it fuses the magnetometer against), so that both agree wherever home is, as PX4's
EKF2 looks its declination up by position. The epoch is fixed, so a run does not depend on the date.
"""

from __future__ import annotations

import math
from functools import lru_cache

from pygeomag import GeoMag

WMM_EPOCH = 2026.0  # decimal year the field is evaluated at
NT_PER_GAUSS = 1e5


@lru_cache(maxsize=1)
def _model() -> GeoMag:
    return GeoMag(coefficients_file="wmm/WMM_2025.COF")


@lru_cache(maxsize=64)
def field_ned_gauss(lat_deg: float, lon_deg: float, alt_m: float = 0.0) -> tuple[float, float, float]:
    """The field (north, east, down) in gauss at a position (degrees, metres above sea level)."""
    r = _model().calculate(glat=lat_deg, glon=lon_deg, alt=alt_m * 1e-3, time=WMM_EPOCH)
    return r.x / NT_PER_GAUSS, r.y / NT_PER_GAUSS, r.z / NT_PER_GAUSS


def declination_inclination_deg(lat_deg: float, lon_deg: float, alt_m: float = 0.0) -> tuple[float, float]:
    """Declination (east of north) and inclination (down from horizontal), degrees."""
    n, e, d = field_ned_gauss(lat_deg, lon_deg, alt_m)
    return math.degrees(math.atan2(e, n)), math.degrees(math.atan2(d, math.hypot(n, e)))
